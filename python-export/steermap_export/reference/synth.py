"""Synthetic artifacts and inputs for the conformance vectors and the benchmark.

Data are shaped like the paper's setting: a behavioural feature lives along a unit direction u;
the source tail (where the gate fires) sits on one side of u and the target tail on the other,
``direction`` deciding which (decrease: source = high tail, increase: source = low tail).
"""

from __future__ import annotations

import math

import numpy as np

from . import builder
from .artifact import Artifact
from .halfprec import BF16Array, to_half

CREATED_AT = "2025-01-01T00:00:00Z"
PROVENANCE = {
    "exporter": "steermap_export.reference.vectors",
    "exporter_version": "1.0.0",
    "data": "synthetic conformance data (fixed seeds)",
}


def unit(rng: np.random.Generator, d: int) -> np.ndarray:
    v = rng.normal(size=d)
    return v / np.linalg.norm(v)


def stored(value) -> np.ndarray:
    """f64 copy of what a tensor value holds after storage."""
    if isinstance(value, BF16Array):
        return value.to_float32().astype(np.float64)
    return np.asarray(value).astype(np.float32).astype(np.float64)


def f32(x) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(x, dtype=np.float32))


def barycentric(plan: str, parts: dict, n: int, t: np.ndarray) -> np.ndarray:
    """B from stored plan parts (f64)."""
    if plan == "dense":
        P = stored(parts["dense"])
        return (P @ t) / P.sum(axis=1)[:, None]
    if plan == "low-rank":
        q, r, g = (stored(parts[k]) for k in ("q", "r", "g"))
        P = (q / g) @ r.T
        return (P @ t) / P.sum(axis=1)[:, None]
    rows, cols = parts["rows"], parts["cols"]
    vals = stored(parts["values"])
    num = np.zeros((n, t.shape[1]))
    mass = np.zeros(n)
    np.add.at(num, rows, vals[:, None] * t[cols])
    np.add.at(mass, rows, vals)
    return num / mass[:, None]


def make_plan(rng, plan: str, n: int, k: int, rank: int | None) -> dict:
    if plan == "dense":
        P = rng.random((n, k)) * (rng.random((n, k)) < 0.6)
        P[np.arange(n), rng.integers(0, k, size=n)] += 0.5
        return {"dense": f32(P / (n * k))}
    if plan == "low-rank":
        r = rank or max(1, min(n, k) // 2)
        q = rng.random((n, r)) + 0.01
        rr = rng.random((k, r)) + 0.01
        return {"q": f32(q / n), "r": f32(rr / k), "g": f32(q.sum(axis=0) / n)}
    if plan == "sparse":
        rows = np.concatenate([np.arange(n), np.arange(n), rng.integers(0, n, size=3)])
        cols = rng.integers(0, k, size=rows.size)
        # three triples repeat an earlier (row, col) pair: duplicates are summed (§4.4)
        rows = np.concatenate([rows, rows[:3]])
        cols = np.concatenate([cols, cols[:3]])
        vals = rng.random(rows.size) + 0.05
        return {
            "rows": np.ascontiguousarray(rows, dtype=np.int64),
            "cols": np.ascontiguousarray(cols, dtype=np.int64),
            "values": f32(vals / rows.size),
        }
    raise ValueError(plan)


def manifest(
    *,
    d: int,
    M: int,
    tokens,
    method: str,
    direction: str = "decrease",
    calibration: str = "none",
    threshold: float = 0.5,
    aggregation: str = "per-token",
    alpha: float = 0.5,
    plan: str = "none",
    target_samples: bool = False,
    half: bool = False,
    policy_type: str = "smolvla",
) -> dict:
    q_low, q_high = (0.05, 0.35) if direction == "decrease" else (0.08, 0.4)
    return builder.new_manifest(
        policy_id="lerobot/smolvla_libero" if policy_type == "smolvla" else "lerobot/pi05-libero",
        policy_type=policy_type,
        hook="model.vlm_with_expert.lm_expert.layers.14",
        hidden_size=d,
        num_steps=M,
        tokens=tokens,
        feature_name="speed",
        feature_definition="sqrt(dx^2+dy^2+dz^2)",
        tau=0.25,
        q_low=q_low,
        q_high=q_high,
        direction=direction,
        method=method,
        alpha=alpha,
        calibration=calibration,
        threshold=threshold,
        aggregation=aggregation,
        plan=plan,
        target_samples=target_samples,
        layer=14,
        half_precision=half,
        created_at=CREATED_AT,
        provenance=dict(PROVENANCE),
    )


def gate(rng, m: int, d: int, u: np.ndarray, sgn: float, calibration: str) -> dict:
    w = sgn * 1.5 * u + 0.05 * rng.normal(size=d)
    b = 0.1 * rng.normal()
    platt = None
    if calibration == "platt":
        platt = (-(2.5 + 0.5 * rng.random()), 0.3 * rng.normal())
    return builder.gate_tensors(m, w, [b], platt=platt)


def dimas_artifact(
    rng,
    *,
    d: int,
    ns,
    tokens,
    direction: str = "decrease",
    calibration: str = "none",
    threshold: float = 0.5,
    aggregation: str = "per-token",
    alpha: float = 0.5,
    plan: str = "none",
    target_samples: bool = False,
    ks=None,
    rank: int | None = None,
    dtypes=("f32", "f32", "f32"),
    duplicate_rows: tuple[int, int] | None = None,
) -> Artifact:
    """A dimas artifact; ``dtypes`` = storage of (source, image, target)."""
    M = len(ns)
    half = any(t != "f32" for t in dtypes)
    target_samples = target_samples or plan != "none"
    man = manifest(
        d=d,
        M=M,
        tokens=tokens,
        method="dimas",
        direction=direction,
        calibration=calibration,
        threshold=threshold,
        aggregation=aggregation,
        alpha=alpha,
        plan=plan,
        target_samples=target_samples,
        half=half,
    )
    u = unit(rng, d)
    sgn = 1.0 if direction == "decrease" else -1.0
    tensors: dict = {}
    for m, n in enumerate(ns):
        tensors |= gate(rng, m, d, u, sgn, calibration)
        X = 0.5 * rng.normal(size=(n, d)) + sgn * 2.0 * u
        if duplicate_rows is not None:
            i, j = duplicate_rows
            X[j] = X[i]
        src = to_half(X, dtypes[0])
        p = f"steps.{m}."
        tensors[p + "source"] = src
        if target_samples:
            k = ks[m] if ks is not None else n + 2
            Tg = to_half(0.5 * rng.normal(size=(k, d)) - sgn * 2.0 * u, dtypes[2])
            tensors[p + "target"] = Tg
        if plan == "none":
            Y = stored(src) - sgn * 4.0 * u + 0.3 * rng.normal(size=(n, d))
        else:
            parts = make_plan(rng, plan, n, k, rank)
            for key, val in parts.items():
                tensors[p + "plan." + key] = val
            Y = barycentric(plan, parts, n, stored(Tg))
        tensors[p + "image"] = to_half(Y, dtypes[1])
    return Artifact(man, tensors)


def linear_artifact(
    rng,
    *,
    d: int,
    M: int,
    tokens,
    method: str,
    direction: str = "decrease",
    calibration: str = "none",
    threshold: float = 0.5,
    aggregation: str = "per-token",
    alpha: float = 0.5,
) -> Artifact:
    man = manifest(
        d=d,
        M=M,
        tokens=tokens,
        method=method,
        direction=direction,
        calibration=calibration,
        threshold=threshold,
        aggregation=aggregation,
        alpha=alpha,
    )
    u = unit(rng, d)
    sgn = 1.0 if direction == "decrease" else -1.0
    tensors: dict = {}
    for m in range(M):
        tensors |= gate(rng, m, d, u, sgn, calibration)
        if method == "mean-difference":
            tensors |= builder.mean_difference_tensors(m, -sgn * 4.0 * u + 0.2 * rng.normal(size=d))
        else:
            wr = sgn * 0.8 * u + 0.1 * rng.normal(size=d)
            s_star = man["feature"]["q_low"] if direction == "decrease" else man["feature"]["q_high"]
            tensors |= builder.regression_tensors(m, wr, [0.2 + 0.1 * rng.normal()], [s_star])
    return Artifact(man, tensors)


# ---------------------------------------------------------------- inputs


def gate_params(artifact: Artifact, m: int) -> tuple[np.ndarray, float, tuple[float, float] | None, float]:
    w = artifact.f64(f"steps.{m}.gate.weight")
    b = float(artifact.f64(f"steps.{m}.gate.bias")[0])
    platt = None
    if artifact.manifest["gate"]["calibration"] == "platt":
        ab = artifact.f64(f"steps.{m}.gate.platt")
        platt = (float(ab[0]), float(ab[1]))
    bound = math.log(1.0 / float(artifact.manifest["gate"]["threshold"]) - 1.0) if platt else 0.0
    return w, b, platt, bound


def with_gate_value(h: np.ndarray, artifact: Artifact, m: int, value: float) -> np.ndarray:
    """Move h along w so that the gate quantity (s, or A·s + B) equals ``value``."""
    w, b, platt, _ = gate_params(artifact, m)
    s_target = value if platt is None else (value - platt[1]) / platt[0]
    s = float(w @ h) + b
    return h + (s_target - s) * w / float(w @ w)


def gate_value_for(rng, artifact: Artifact, m: int, fire: bool) -> float:
    """A gate quantity that fires (or not) with a comfortable margin."""
    _, _, platt, bound = gate_params(artifact, m)
    off = 0.05 + 2.5 * rng.random()
    if platt is None:
        return off if fire else -off
    return bound - off if fire else bound + off
