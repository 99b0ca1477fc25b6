"""Convenience constructors for writers (the fitting tools).

Example::

    from steermap_export.reference import builder, Artifact, write_file
    man = builder.new_manifest(
        policy_id="lerobot/smolvla_libero", policy_type="smolvla",
        hook="model.vlm_with_expert.lm_expert.layers.14", hidden_size=720, num_steps=10,
        tokens=[0], feature_name="speed", tau=0.25, q_low=0.1, q_high=0.4,
        direction="decrease", method="dimas", created_at="2025-01-01T00:00:00Z")
    tensors = {}
    for m in range(10):
        tensors |= builder.gate_tensors(m, w[m], b[m], platt=(A[m], B[m]))
        tensors |= builder.dimas_tensors(m, source[m], image[m])
    write_file("speed.steer.safetensors", Artifact(man, tensors))
"""

from __future__ import annotations

import numpy as np

from .halfprec import to_half
from .manifest import FORMAT, FORMAT_VERSION


def new_manifest(
    *,
    policy_id: str,
    policy_type: str,
    hook: str,
    hidden_size: int,
    num_steps: int,
    tokens,
    feature_name: str,
    tau: float,
    q_low: float,
    q_high: float,
    direction: str,
    method: str,
    alpha: float = 0.5,
    calibration: str = "platt",
    threshold: float = 0.5,
    aggregation: str = "per-token",
    plan: str = "none",
    target_samples: bool = False,
    activation_dtype: str = "f32",
    layer: int | None = None,
    feature_definition: str | None = None,
    half_precision: bool = False,
    created_at: str | None = None,
    provenance: dict | None = None,
    format_version: str = FORMAT_VERSION,
) -> dict:
    """A manifest dict with format/version/requires filled in (§3).

    ``created_at`` (RFC 3339) is never taken from the clock (§3.6); pass it explicitly.
    ``map`` is emitted only for ``dimas``.
    """
    prov = dict(provenance or {})
    prov.setdefault("exporter", "steermap_export")
    if created_at is not None:
        prov["created_at"] = created_at
    target = {
        "policy_id": policy_id,
        "policy_type": policy_type,
        "hook": hook,
        "hidden_size": int(hidden_size),
        "num_steps": int(num_steps),
        "tokens": [int(t) for t in tokens],
        "activation_dtype": activation_dtype,
    }
    if layer is not None:
        target["layer"] = int(layer)
    feature = {
        "name": feature_name,
        "tau": float(tau),
        "q_low": float(q_low),
        "q_high": float(q_high),
        "direction": direction,
    }
    if feature_definition is not None:
        feature["definition"] = feature_definition
    man = {
        "format": FORMAT,
        "format_version": format_version,
        "requires": ["half-precision"] if half_precision else [],
        "target": target,
        "feature": feature,
        "method": method,
        "alpha": float(alpha),
        "gate": {
            "kind": "linear",
            "calibration": calibration,
            "threshold": float(threshold),
            "aggregation": aggregation,
        },
        "provenance": prov,
    }
    if method == "dimas":
        man["map"] = {"plan": plan, "target_samples": bool(target_samples)}
    return man


def _f32(x, shape=None) -> np.ndarray:
    a = np.ascontiguousarray(np.asarray(x, dtype=np.float32))
    return a.reshape(shape) if shape is not None else a


def gate_tensors(m: int, weight, bias, platt=None) -> dict:
    """``steps.{m}.gate.*``; ``platt`` is (A, B) or None."""
    t = {f"steps.{m}.gate.weight": _f32(weight).reshape(-1), f"steps.{m}.gate.bias": _f32(bias, (1,))}
    if platt is not None:
        t[f"steps.{m}.gate.platt"] = _f32(platt, (2,))
    return t


def dimas_tensors(
    m: int,
    source,
    image,
    target=None,
    *,
    dtype: str = "f32",
    dense=None,
    low_rank=None,
    sparse=None,
) -> dict:
    """``steps.{m}.source/image[/target]`` (stored as ``dtype`` f32/f16/bf16) and one plan.

    ``low_rank`` is (Q, R, g); ``sparse`` is (rows, cols, values). Plans are oriented source
    rows x target columns (§4.1).
    """
    p = f"steps.{m}."
    t = {p + "source": to_half(source, dtype), p + "image": to_half(image, dtype)}
    if target is not None:
        t[p + "target"] = to_half(target, dtype)
    if dense is not None:
        t[p + "plan.dense"] = _f32(dense)
    if low_rank is not None:
        q, r, g = low_rank
        t[p + "plan.q"], t[p + "plan.r"], t[p + "plan.g"] = _f32(q), _f32(r), _f32(g).reshape(-1)
    if sparse is not None:
        rows, cols, vals = sparse
        t[p + "plan.rows"] = np.ascontiguousarray(rows, dtype=np.int64).reshape(-1)
        t[p + "plan.cols"] = np.ascontiguousarray(cols, dtype=np.int64).reshape(-1)
        t[p + "plan.values"] = _f32(vals).reshape(-1)
    return t


def mean_difference_tensors(m: int, shift) -> dict:
    return {f"steps.{m}.shift": _f32(shift).reshape(-1)}


def regression_tensors(m: int, weight, bias, target) -> dict:
    """``target`` is s*, the feature value the regression shift aims at."""
    return {
        f"steps.{m}.regression.weight": _f32(weight).reshape(-1),
        f"steps.{m}.regression.bias": _f32(bias, (1,)),
        f"steps.{m}.regression.target": _f32(target, (1,)),
    }
