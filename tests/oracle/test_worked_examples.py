"""Hand-derived worked examples, one per method × aggregation, plus Platt, F16, the manifest's
default α, a nearest-neighbour tie, s = 0 exactly, several steps and α = 0.

Each artifact is tiny (d = 2 or 3, n ≤ 3) and written here with ``safetensors`` and ``json``
(spec §2–§4). The expected numbers are literals worked out by hand, the arithmetic in the
comment beside them. Every value is a small dyadic rational, so any implementation computing in
f32 or wider gets exactly these bits: each runner is compared byte for byte, not with the
§10.3 tolerance. Runners: the closed-form oracle, the Python reference implementation and,
where it is built, the Rust CLI (``steermap apply``).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

sys.path.insert(0, str(Path(__file__).resolve().parent))
import closed_form  # a sibling module, found through the sys.path entry above

ROOT = Path(__file__).resolve().parents[2]
F16_POINT_ONE = 0.0999755859375  # float16(0.1) = 0x2E66 = 1638.4 rounded to 1638, / 2^14
F16_MAX = 65504.0


@dataclass(frozen=True)
class Call:
    block: list[list[float]]  # n_tokens × d
    expected: list[list[float]]
    steered: list[int]
    alpha: float | None  # None: the manifest's default α
    step: int = 0


@dataclass(frozen=True)
class Example:
    name: str
    method: str
    aggregation: str
    tokens: list[int]
    steps: list[dict[str, np.ndarray]]  # per step, tensor names without "steps.{m}."
    calls: list[Call]
    alpha: float = 0.5  # the manifest's default
    calibration: str = "none"
    threshold: float = 0.5

    @property
    def hidden_size(self) -> int:
        return len(self.calls[0].block[0])


def f32(*values: float) -> np.ndarray:
    return np.array(values, dtype=np.float32)


def gate(weight: list[float], bias: float, platt: tuple[float, float] | None = None) -> dict:
    tensors = {"gate.weight": f32(*weight), "gate.bias": f32(bias)}
    if platt is not None:
        tensors["gate.platt"] = f32(*platt)
    return tensors


def regression(weight: list[float], bias: float, target: float) -> dict:
    return {
        "regression.weight": f32(*weight),
        "regression.bias": f32(bias),
        "regression.target": f32(target),
    }


def rows(values: list[list[float]], dtype=np.float32) -> np.ndarray:
    return np.array(values, dtype=dtype)


EXAMPLES = [
    Example(
        name="dimas-per-token",
        method="dimas",
        aggregation="per-token",
        tokens=[0, 1],
        alpha=0.25,
        steps=[
            gate([1, 0], -1)  # s = h₀ − 1
            | {"source": rows([[2, 0], [4, 0], [2, 2]]), "image": rows([[-0.0, 1], [0, 3], [1, 1]])}
        ],
        calls=[
            Call(
                block=[[4, 1], [0.5, 0], [9, 9]],
                # t0: s = 3 fires; ‖h−X‖² = 5, 1, 5 → y = (0, 3); 0.5·(4, 1) + 0.5·(0, 3) = (2, 2)
                # t1: s = −0.5, no fire; t2 is not selected (its s = 8 is never looked at)
                expected=[[2, 2], [0.5, 0], [9, 9]],
                steered=[0],
                alpha=0.5,
            ),
            Call(
                block=[[1, 5], [2.5, 1.5], [0, 0]],
                # t0: s = 0 is not > 0; t1: s = 1.5, ‖h−X‖² = 2.5, 4.5, 0.5 → y = (1, 1);
                # default α 0.25: 0.75·(2.5, 1.5) + 0.25·(1, 1) = (2.125, 1.375)
                expected=[[1, 5], [2.125, 1.375], [0, 0]],
                steered=[1],
                alpha=None,
            ),
            Call(
                block=[[3, 0], [5, 0]],
                # t0: s = 2, ‖h−X‖² = 1, 1, 5: a tie, lowest index → exactly y = (−0.0, 1)
                # t1: s = 4, ‖h−X‖² = 9, 1, 13 → exactly y = (0, 3)
                expected=[[-0.0, 1], [0, 3]],
                steered=[0, 1],
                alpha=1.0,
            ),
        ],
    ),
    Example(
        name="dimas-majority",
        method="dimas",
        aggregation="majority",
        tokens=[0, 1, 2],
        steps=[gate([1, 0], 0) | {"source": rows([[1, 0], [3, 0]]), "image": rows([[0, 1], [0, 3]])}],
        calls=[
            Call(
                block=[[1, 1], [-1, 0], [3, 2], [8, 8]],
                # fires on t0 (s = 1) and t2 (s = 3): 2·2 > 3, all of T steered, each by its own
                # nearest row: t0 ‖h−X‖² = 1, 5 → 0.5·(1, 1) + 0.5·(0, 1) = (0.5, 1);
                # t1 4, 16 → 0.5·(−1, 0) + 0.5·(0, 1) = (−0.5, 0.5);
                # t2 8, 4 → 0.5·(3, 2) + 0.5·(0, 3) = (1.5, 2.5); t3 is not selected
                expected=[[0.5, 1], [-0.5, 0.5], [1.5, 2.5], [8, 8]],
                steered=[0, 1, 2],
                alpha=0.5,
            ),
            Call(
                block=[[-1, 0], [2, 0], [-2, 1], [8, 8]],
                # fires on t1 only: 2·1 < 3, nothing steered
                expected=[[-1, 0], [2, 0], [-2, 1], [8, 8]],
                steered=[],
                alpha=0.5,
            ),
        ],
    ),
    Example(
        name="dimas-token-mean",
        method="dimas",
        aggregation="token-mean",
        tokens=[0, 1],
        steps=[gate([1, 0], 0) | {"source": rows([[1, 0], [3, 0]]), "image": rows([[0, 1], [0, 3]])}],
        calls=[
            Call(
                block=[[3, 0.5], [-1, 0.5]],
                # h̄ = (1, 0.5), s = 1 fires, so t1 is steered although its own s = −1;
                # t0 ‖h−X‖² = 4.25, 0.25 → y = (0, 3); t1 4.25, 16.25 → y = (0, 1); α = 1: y
                expected=[[0, 3], [0, 1]],
                steered=[0, 1],
                alpha=1.0,
            ),
            Call(
                block=[[1, 0], [-3, 0]],
                # h̄ = (−1, 0), s = −1: nothing steered although t0's own s = 1
                expected=[[1, 0], [-3, 0]],
                steered=[],
                alpha=1.0,
            ),
        ],
    ),
    Example(
        name="mean-difference-per-token-two-steps",
        method="mean-difference",
        aggregation="per-token",
        tokens=[1],
        steps=[
            gate([0, 1, 0], 0) | {"shift": f32(1, -2, 0.5)},
            gate([0, 1, 0], 0) | {"shift": f32(-4, 0, 0)},
        ],
        calls=[
            Call(
                block=[[7, 7, 7], [1, 2, 3]],
                # t1: s = 2 fires; (1, 2, 3) + 0.5·(1, −2, 0.5) = (1.5, 1, 3.25); t0 not selected
                expected=[[7, 7, 7], [1.5, 1, 3.25]],
                steered=[1],
                alpha=0.5,
            ),
            Call(
                block=[[7, 7, 7], [1, -2, 3]],
                # t1: s = −2, no fire
                expected=[[7, 7, 7], [1, -2, 3]],
                steered=[],
                alpha=0.5,
            ),
            Call(
                block=[[7, 7, 7], [1, 2, 3]],
                # step 1's shift: (1, 2, 3) + 0.5·(−4, 0, 0) = (−1, 2, 3)
                expected=[[7, 7, 7], [-1, 2, 3]],
                steered=[1],
                alpha=0.5,
                step=1,
            ),
            Call(
                block=[[7, 7, 7], [-0.0, 2, 3]],
                # α = 0: t1 fires and is reported, the block keeps its bits (−0.0 included)
                expected=[[7, 7, 7], [-0.0, 2, 3]],
                steered=[1],
                alpha=0.0,
            ),
        ],
    ),
    Example(
        name="mean-difference-majority",
        method="mean-difference",
        aggregation="majority",
        tokens=[0, 1, 2, 3],
        alpha=1.0,
        steps=[gate([1, 0], 0) | {"shift": f32(0, 1)}],
        calls=[
            Call(
                block=[[1, 0], [2, 5], [-1, 0], [3, -1]],
                # fires on t0, t1, t3: 2·3 > 4, all of T get h + (0, 1)
                expected=[[1, 1], [2, 6], [-1, 1], [3, 0]],
                steered=[0, 1, 2, 3],
                alpha=None,
            ),
            Call(
                block=[[1, 0], [-1, 0], [2, 0], [-2, 0]],
                # fires on t0, t2: 2·2 = 4 is not > 4, nothing steered
                expected=[[1, 0], [-1, 0], [2, 0], [-2, 0]],
                steered=[],
                alpha=None,
            ),
        ],
    ),
    Example(
        name="mean-difference-token-mean-platt",
        method="mean-difference",
        aggregation="token-mean",
        tokens=[0, 1],
        calibration="platt",
        threshold=0.2,  # fires iff A·s + B < ln(1/0.2 − 1) = ln 4 ≈ 1.386
        steps=[gate([1, 1], 0, platt=(-2, 1)) | {"shift": f32(-1, 0.5)}],
        calls=[
            Call(
                block=[[0.25, -0.5], [-0.5, 0.5]],
                # h̄ = (−0.125, 0), s = −0.125 < 0, yet A·s + B = 1.25 < 1.386 (p ≈ 0.223 > 0.2)
                # fires; h + 0.5·(−1, 0.5): (−0.25, −0.25), (−1, 0.75)
                expected=[[-0.25, -0.25], [-1, 0.75]],
                steered=[0, 1],
                alpha=0.5,
            ),
            Call(
                block=[[-0.5, 0], [0, -0.5]],
                # h̄ = (−0.25, −0.25), s = −0.5, A·s + B = 2 ≥ 1.386 (p ≈ 0.119): no fire
                expected=[[-0.5, 0], [0, -0.5]],
                steered=[],
                alpha=0.5,
            ),
        ],
    ),
    Example(
        name="regression-per-token",
        method="regression",
        aggregation="per-token",
        tokens=[0, 1, 2],
        alpha=1.0,
        steps=[gate([1, 0], 0) | regression([0, 2], 1, 0)],  # ŝ = 2·h₁ + 1, s* = 0, ‖w_r‖² = 4
        calls=[
            Call(
                block=[[5, 1], [2, -1], [-1, 3]],
                # t0: ŝ = 3, δ = (0 − 3)·(0, 2)/4 = (0, −1.5), + 0.5·δ = (5, 0.25)
                # t1: ŝ = −1, δ = (0, 0.5), + 0.5·δ = (2, −0.75); t2: s = −1, no fire
                expected=[[5, 0.25], [2, -0.75], [-1, 3]],
                steered=[0, 1],
                alpha=0.5,
            ),
            Call(
                block=[[1, 0.5], [-2, 0], [0.5, -1]],
                # default α 1: t0 ŝ = 2, δ = (0, −1) → (1, −0.5); t1 s = −2, no fire;
                # t2 ŝ = −1, δ = (0, 0.5) → (0.5, −0.5); both land on ŝ = s* = 0
                expected=[[1, -0.5], [-2, 0], [0.5, -0.5]],
                steered=[0, 2],
                alpha=None,
            ),
        ],
    ),
    Example(
        name="regression-majority",
        method="regression",
        aggregation="majority",
        tokens=[0, 1, 2],
        steps=[gate([0, 0, 1], 0) | regression([1, 1, 0], 0, 2)],  # ŝ = h₀ + h₁, ‖w_r‖² = 2
        calls=[
            Call(
                block=[[1, 0, 1], [0, 0, -1], [3, 2, 1]],
                # fires on t0, t2 (s = h₂ = 1): 2·2 > 3, all steered, each with its own ŝ:
                # t0 ŝ = 1, δ = (2 − 1)·(1, 1, 0)/2 → (1.5, 0.5, 1); t1 ŝ = 0, δ = (1, 1, 0)
                # → (1, 1, −1); t2 ŝ = 5, δ = (−1.5, −1.5, 0) → (1.5, 0.5, 1)
                expected=[[1.5, 0.5, 1], [1, 1, -1], [1.5, 0.5, 1]],
                steered=[0, 1, 2],
                alpha=1.0,
            ),
            Call(
                block=[[1, 0, 1], [0, 0, -1], [3, 2, -1]],
                # fires on t0 only: 2·1 < 3, nothing steered
                expected=[[1, 0, 1], [0, 0, -1], [3, 2, -1]],
                steered=[],
                alpha=1.0,
            ),
        ],
    ),
    Example(
        name="regression-token-mean",
        method="regression",
        aggregation="token-mean",
        tokens=[0, 1],
        steps=[gate([1, 0], 0) | regression([0, 2], 1, 0)],  # ŝ = 2·h₁ + 1, s* = 0
        calls=[
            Call(
                block=[[1, 1], [3, 3], [4, 4]],
                # h̄ = (2, 2), s = 2 fires; ŝ(h̄) = 5, one δ = (0 − 5)·(0, 2)/4 = (0, −2.5) for
                # both (per token it would be (0, −1.5) and (0, −3.5)); t2 is not selected
                expected=[[1, -1.5], [3, 0.5], [4, 4]],
                steered=[0, 1],
                alpha=1.0,
            ),
            Call(
                block=[[-1, 0], [-3, 0], [4, 4]],
                # h̄ = (−2, 0), s = −2: nothing steered
                expected=[[-1, 0], [-3, 0], [4, 4]],
                steered=[],
                alpha=1.0,
            ),
        ],
    ),
    Example(
        name="dimas-f16-samples",
        method="dimas",
        aggregation="per-token",
        tokens=[0],
        alpha=1.0,
        steps=[
            gate([1, 0], 0)
            | {
                "source": rows([[1, 0], [3, 0]], np.float16),
                "image": rows([[0.1, 1], [-1.5, F16_MAX]], np.float16),
            }
        ],
        calls=[
            Call(
                block=[[0.75, 0]],
                # s = 0.75; ‖h−X‖² = 0.0625, 5.0625 → exactly y = (f16(0.1), 1), widened exactly
                expected=[[F16_POINT_ONE, 1]],
                steered=[0],
                alpha=None,
            ),
            Call(
                block=[[2.5, 0.5]],
                # ‖h−X‖² = 2.5, 0.5 → y = (−1.5, 65504); 0.5·(2.5, 0.5) + 0.5·y = (0.5, 32752.25)
                expected=[[0.5, 32752.25]],
                steered=[0],
                alpha=0.5,
            ),
        ],
    ),
]


# ---------------------------------------------------------------- writing the artifact (§2–§4)


def manifest_for(example: Example) -> dict:
    half_precision = any(t.dtype == np.float16 for step in example.steps for t in step.values())
    manifest = {
        "format": "steermap",
        "format_version": "1.0",
        "requires": ["half-precision"] if half_precision else [],
        "target": {
            "policy_id": "tests/oracle",
            "policy_type": "worked-example",
            "hook": "model.layers.0",
            "hidden_size": example.hidden_size,
            "num_steps": len(example.steps),
            "tokens": example.tokens,
            "activation_dtype": "f32",
        },
        "feature": {
            "name": "speed",
            "tau": 0.25,
            "q_low": 0.05,
            "q_high": 0.35,
            "direction": "decrease",
        },
        "method": example.method,
        "alpha": example.alpha,
        "gate": {
            "kind": "linear",
            "calibration": example.calibration,
            "threshold": example.threshold,
            "aggregation": example.aggregation,
        },
        "provenance": {"data": "hand-derived worked example"},
    }
    if example.method == "dimas":
        manifest["map"] = {"plan": "none", "target_samples": False}
    return manifest


def write_artifact(example: Example, directory: Path) -> Path:
    path = directory / f"{example.name}.steer.safetensors"
    tensors = {f"steps.{m}.{name}": tensor for m, step in enumerate(example.steps) for name, tensor in step.items()}
    manifest_text = json.dumps(manifest_for(example), sort_keys=True, separators=(",", ":"))
    save_file(tensors, str(path), metadata={"steermap": manifest_text})
    return path


# ---------------------------------------------------------------- the three runners


def run_closed_form(artifact_path: Path, call: Call) -> tuple[np.ndarray, list[int]]:
    artifact = closed_form.load_artifact(artifact_path)
    block = rows(call.block)
    return closed_form.apply(artifact, call.step, block.tobytes(), len(block), call.alpha)


def run_reference(artifact_path: Path, call: Call) -> tuple[np.ndarray, list[int]]:
    from steermap_export.reference import Steerer, read_file

    block = rows(call.block)
    out, steered = Steerer(read_file(artifact_path)).apply(call.step, block, len(block), call.alpha)
    return np.asarray(out, dtype=np.float32), list(steered)


def steermap_binary() -> Path:
    """STEERMAP_BIN if set (an out-of-tree build), else the workspace's release build."""
    return Path(os.environ.get("STEERMAP_BIN", ROOT / "target" / "release" / "steermap"))


def run_rust_cli(artifact_path: Path, call: Call) -> tuple[np.ndarray, list[int]]:
    binary = steermap_binary()
    if not binary.is_file():
        message = f"the Rust CLI {binary} is not built (cargo build --release)"
        if os.environ.get("CI"):
            pytest.fail(message + "; CI must check the worked examples against it")
        pytest.skip(message)
    directory = artifact_path.parent
    input_path, output_path = directory / "input.safetensors", directory / "output.safetensors"
    save_file({"hidden": rows(call.block)}, str(input_path))
    command = [binary, "apply", artifact_path, "--input", input_path, "--output", output_path]
    command += ["--step", str(call.step)]
    if call.alpha is not None:  # every α here is exact in f32, the CLI's type for --alpha
        command += ["--alpha", repr(call.alpha)]
    result = subprocess.run(list(map(str, command)), capture_output=True, text=True, check=False)
    assert result.returncode == 0, result.stderr
    output = load_file(str(output_path))
    steered = np.flatnonzero(output["steered"].reshape(-1)).tolist()
    return output["hidden"].astype(np.float32), steered


RUNNERS = {"closed-form": run_closed_form, "reference": run_reference, "rust-cli": run_rust_cli}


@pytest.mark.parametrize("runner", RUNNERS)
@pytest.mark.parametrize("example", EXAMPLES, ids=[e.name for e in EXAMPLES])
def test_worked_example(example: Example, runner: str, tmp_path: Path):
    artifact_path = write_artifact(example, tmp_path)
    for i, call in enumerate(example.calls):
        got, steered = RUNNERS[runner](artifact_path, call)
        expected = rows(call.expected)
        where = f"{example.name} call {i}"
        assert steered == call.steered, f"{where}: steered {steered}, hand {call.steered}"
        # Exact bits: −0.0 must stay −0.0 (§6.5) and dyadic inputs leave no rounding slack.
        assert got.reshape(expected.shape).tobytes() == expected.tobytes(), (
            f"{where}: got {got.reshape(expected.shape).tolist()}, hand {call.expected}"
        )


def test_examples_cover_every_method_and_aggregation():
    covered = {(e.method, e.aggregation) for e in EXAMPLES}
    methods = ("dimas", "mean-difference", "regression")
    aggregations = ("per-token", "majority", "token-mean")
    assert covered >= {(m, a) for m in methods for a in aggregations}
    assert any(e.calibration == "platt" for e in EXAMPLES)
    assert any(t.dtype == np.float16 for e in EXAMPLES for s in e.steps for t in s.values())
