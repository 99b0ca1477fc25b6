"""The fitted map as spec §4.1 tensors: ``steps.{m}.source/image[/target][/plan.*]``.

Shared by the fitter and the legacy converter, so that a DiMaS step is written one way.
"""

from __future__ import annotations

import numpy as np

from ..reference import builder, to_half
from ..reference.halfprec import BF16Array
from .transport import PLAN_KINDS as PLAN_KIND
from .transport import Plan

__all__ = ["PLAN_KIND", "dimas_step_tensors", "plan_tensors", "placeholder_plan"]


def plan_tensors(m: int, plan: Plan) -> dict:
    p = f"steps.{m}."
    pl = plan.astype(np.float32)
    if pl.kind == "dense":
        return {p + "plan.dense": pl.dense}
    if pl.kind == "low-rank":
        return {p + "plan.q": pl.q, p + "plan.r": pl.r, p + "plan.g": pl.g.reshape(-1)}
    return {
        p + "plan.rows": np.ascontiguousarray(pl.rows, dtype=np.int64),
        p + "plan.cols": np.ascontiguousarray(pl.cols, dtype=np.int64),
        p + "plan.values": pl.values,
    }


def placeholder_plan(kind: str) -> Plan:
    """A 1 x 1 plan of layout ``kind`` (for a step that is exported but never fires)."""
    one = np.ones((1, 1))
    if kind == "dense":
        return Plan("dense", (1, 1), dense=one)
    if kind == "low-rank":
        return Plan("low-rank", (1, 1), q=one, r=one, g=np.ones(1))
    return Plan("sparse", (1, 1), rows=np.zeros(1, np.int64), cols=np.zeros(1, np.int64), values=np.ones(1))


def _round_to(x, dtype: str) -> np.ndarray:
    """Values exactly as they will be stored (f32 / f16 / bf16), as float64."""
    v = to_half(np.asarray(x, dtype=np.float64).astype(np.float32), dtype)
    return (v.to_float32() if isinstance(v, BF16Array) else np.asarray(v, dtype=np.float32)).astype(np.float64)


def dimas_step_tensors(
    m: int, source, plan: Plan, targets, *, store_plan: bool, store_targets: bool, dtype: str = "f32"
) -> tuple[dict, np.ndarray]:
    """``steps.{m}.source/image[/target][/plan.*]`` for a plan oriented source rows x target cols.

    Images are the barycentric projection computed in f64 from the plan and
    targets *as stored* (f32 plan, ``dtype`` targets), so that §4.4 deep
    validation re-derives them within its tolerance. Returns (tensors, images).
    """
    if store_plan:
        t_used = _round_to(targets, dtype)
        p_used = plan.astype(np.float32)
    else:
        t_used = np.asarray(targets, dtype=np.float64)
        p_used = plan
    images = p_used.barycentric(t_used)
    t = builder.dimas_tensors(m, source, images, targets if store_targets else None, dtype=dtype)
    if store_plan:
        t |= plan_tensors(m, plan)
    return t, images
