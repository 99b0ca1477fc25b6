"""A second apply path for steermap artifacts (spec §6), written to be read beside the spec.

It shares no code with ``steermap_export``: the artifact is read with the ``safetensors``
package's numpy loader and the manifest with ``json``. Every quantity is a Python float (f64),
every loop is brute force, and each output value is rounded to f32 once, at the end.

Dot products and squared distances are summed with ``math.fsum`` (correctly rounded), so the
result does not depend on a summation order. Products of two f32 values are exact in f64, so a
gate score ``w·h + b`` on an input token is the exactly rounded real score.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from safetensors import safe_open


class CallError(Exception):
    """A §6.1 check failed; ``code`` is the §8 error code."""

    def __init__(self, code: str) -> None:
        super().__init__(code)
        self.code = code


Vector = list[float]


@dataclass
class Step:
    """The tensors of one step that §6 reads, as f64 values."""

    gate_weight: Vector
    gate_bias: float
    platt: tuple[float, float] | None = None  # (A, B), only with calibration "platt"
    source: list[Vector] | None = None  # dimas
    image: list[Vector] | None = None  # dimas
    shift: Vector | None = None  # mean-difference
    regression_weight: Vector | None = None  # regression
    regression_bias: float = 0.0
    regression_target: float = 0.0  # s*


@dataclass
class Artifact:
    manifest: dict
    steps: list[Step]

    @property
    def hidden_size(self) -> int:
        return self.manifest["target"]["hidden_size"]

    @property
    def tokens(self) -> list[int]:
        return self.manifest["target"]["tokens"]


# ---------------------------------------------------------------- reading (§2–§4)


def _bfloat16_tensor(path: Path, name: str) -> np.ndarray:
    """numpy has no bfloat16, so read the raw bytes via the §2.1 layout and widen them:
    a bfloat16 is the upper 16 bits of an f32 (§4.2: the conversion is exact)."""
    data = path.read_bytes()
    (header_len,) = struct.unpack("<Q", data[:8])
    entry = json.loads(data[8 : 8 + header_len])[name]
    begin, end = entry["data_offsets"]
    buffer_start = 8 + header_len
    bits = np.frombuffer(data[buffer_start + begin : buffer_start + end], dtype="<u2")
    return (bits.astype(np.uint32) << 16).view(np.float32).reshape(entry["shape"])


def _tensor(handle, path: Path, name: str) -> np.ndarray:
    """One tensor as f64 (F32 and F16 convert exactly; BF16 is widened by hand)."""
    if handle.get_slice(name).get_dtype() == "BF16":
        return _bfloat16_tensor(path, name).astype(np.float64)
    return handle.get_tensor(name).astype(np.float64)


def load_artifact(path: str | Path) -> Artifact:
    """Reads the manifest and the tensors §6 needs. It assumes a valid artifact: validation
    (§2.2, §3, §4.3) is not what this oracle checks."""
    path = Path(path)
    with safe_open(str(path), framework="numpy") as handle:
        manifest = json.loads(handle.metadata()["steermap"])
        method = manifest["method"]
        platt = manifest["gate"]["calibration"] == "platt"
        steps = []
        for m in range(manifest["target"]["num_steps"]):

            def read(suffix: str, m: int = m) -> np.ndarray:
                return _tensor(handle, path, f"steps.{m}.{suffix}")

            step = Step(gate_weight=read("gate.weight").tolist(), gate_bias=float(read("gate.bias")[0]))
            if platt:
                a, b = read("gate.platt").tolist()
                step.platt = (a, b)
            if method == "dimas":
                step.source = read("source").tolist()
                step.image = read("image").tolist()
            elif method == "mean-difference":
                step.shift = read("shift").tolist()
            else:
                step.regression_weight = read("regression.weight").tolist()
                step.regression_bias = float(read("regression.bias")[0])
                step.regression_target = float(read("regression.target")[0])
            steps.append(step)
    return Artifact(manifest, steps)


# ---------------------------------------------------------------- the formulas (§6.2–§6.4)


def dot(u: Vector, v: Vector) -> float:
    return math.fsum(a * b for a, b in zip(u, v, strict=True))


def squared_distance(u: Vector, v: Vector) -> float:
    return math.fsum((a - b) ** 2 for a, b in zip(u, v, strict=True))


def gate_fires(artifact: Artifact, step: Step, h: Vector) -> bool:
    """§6.2: s = w·h + b; fires iff s > 0, or with Platt iff A·s + B < ln(1/t − 1)."""
    s = math.fsum([*(w * x for w, x in zip(step.gate_weight, h, strict=True)), step.gate_bias])
    if step.platt is None:
        return s > 0.0
    a, b = step.platt
    threshold = artifact.manifest["gate"]["threshold"]
    return a * s + b < math.log(1.0 / threshold - 1.0)


def token_mean(rows: list[Vector]) -> Vector:
    """h̄ = (1/|T|) Σ_{p∈T} H_p, per coordinate."""
    return [math.fsum(column) / len(rows) for column in zip(*rows, strict=True)]


def steered_tokens(artifact: Artifact, step: Step, block: list[Vector]) -> list[int]:
    """§6.3: which selected tokens the maps change."""
    selected = artifact.tokens
    aggregation = artifact.manifest["gate"]["aggregation"]
    if aggregation == "per-token":
        return [p for p in selected if gate_fires(artifact, step, block[p])]
    if aggregation == "majority":
        fired = sum(gate_fires(artifact, step, block[p]) for p in selected)
        return list(selected) if 2 * fired > len(selected) else []
    if aggregation == "token-mean":
        mean = token_mean([block[p] for p in selected])
        return list(selected) if gate_fires(artifact, step, mean) else []
    raise ValueError(f"unknown aggregation {aggregation!r}")


def nearest_source_row(source: list[Vector], h: Vector) -> int:
    """argmin_i ‖h − X⁻_i‖²; the strict < keeps the lowest index on a tie."""
    best_index, best_distance = 0, squared_distance(h, source[0])
    for i in range(1, len(source)):
        distance = squared_distance(h, source[i])
        if distance < best_distance:
            best_index, best_distance = i, distance
    return best_index


def regression_delta(step: Step, h: Vector) -> Vector:
    """δ = (s* − ŝ)·w_r/‖w_r‖², with ŝ = w_r·h + b_r."""
    w = step.regression_weight
    s_hat = math.fsum([*(a * b for a, b in zip(w, h, strict=True)), step.regression_bias])
    norm2 = dot(w, w)
    return [(step.regression_target - s_hat) * wj / norm2 for wj in w]


def steer_token(artifact: Artifact, step: Step, h: Vector, alpha: float, delta: Vector | None):
    """§6.4 for one steered token, in f64. ``delta`` is the shared token-mean regression δ."""
    method = artifact.manifest["method"]
    if method == "dimas":
        y = step.image[nearest_source_row(step.source, h)]
        if alpha == 1.0:
            return list(y)  # §6.5: exactly y (0·h + y would turn y = −0.0 into +0.0)
        return [(1.0 - alpha) * hj + alpha * yj for hj, yj in zip(h, y, strict=True)]
    if method == "mean-difference":
        return [hj + alpha * dj for hj, dj in zip(h, step.shift, strict=True)]
    if method == "regression":
        delta = delta if delta is not None else regression_delta(step, h)
        return [hj + alpha * dj for hj, dj in zip(h, delta, strict=True)]
    raise ValueError(f"unknown method {method!r}")


# ---------------------------------------------------------------- the call (§6.1, §6.5, §6.6)


def check_call(artifact: Artifact, step_index, hidden: bytes, n_tokens, alpha) -> float:
    """§6.1, in the spec's order; returns the α to use."""
    if alpha is None:
        alpha = artifact.manifest["alpha"]
    is_number = isinstance(alpha, int | float) and not isinstance(alpha, bool)
    if not is_number or not math.isfinite(alpha) or not 0.0 <= alpha <= 1.0:
        raise CallError("invalid_alpha")
    if not isinstance(step_index, int) or not 0 <= step_index < len(artifact.steps):
        raise CallError("step_out_of_range")
    # Python integers do not overflow, so n_tokens·d is compared exactly (§6.1.3).
    if len(hidden) % 4 != 0 or len(hidden) // 4 != n_tokens * artifact.hidden_size:
        raise CallError("hidden_size_mismatch")
    if max(artifact.tokens) >= n_tokens:
        raise CallError("token_out_of_range")
    if not all(math.isfinite(x) for x in struct.unpack(f"<{len(hidden) // 4}f", hidden)):
        raise CallError("non_finite_input")
    return float(alpha)


def apply(
    artifact: Artifact, step_index: int, hidden: bytes, n_tokens: int, alpha: float | None = None
) -> tuple[np.ndarray, list[int]]:
    """§6: ``hidden`` is the block as f32 little-endian bytes; ``alpha`` None takes the
    manifest's default. Returns (the new block as a flat f32 array, the steered positions);
    raises CallError for a §6.1 failure."""
    alpha = check_call(artifact, step_index, hidden, n_tokens, alpha)
    d = artifact.hidden_size
    values = np.frombuffer(hidden, dtype="<f4")
    block = [values[p * d : (p + 1) * d].astype(np.float64).tolist() for p in range(n_tokens)]
    step = artifact.steps[step_index]
    steered = steered_tokens(artifact, step, block)
    out = values.copy()  # unselected and unsteered tokens keep their exact bits
    if alpha == 0.0:
        return out, steered  # §6.5: bit-for-bit unchanged (h + 0·δ would turn −0.0 into +0.0)
    shared_delta = None  # §6.4: with token-mean, regression computes ŝ once, on h̄
    is_regression = artifact.manifest["method"] == "regression"
    if is_regression and artifact.manifest["gate"]["aggregation"] == "token-mean":
        shared_delta = regression_delta(step, token_mean([block[p] for p in artifact.tokens]))
    for p in steered:
        new_row = steer_token(artifact, step, block[p], alpha, shared_delta)
        with np.errstate(over="ignore"):  # §6.8: an overflow rounds to ±Inf, as computed
            out[p * d : (p + 1) * d] = np.array(new_row, dtype=np.float64).astype(np.float32)
    return out, steered
