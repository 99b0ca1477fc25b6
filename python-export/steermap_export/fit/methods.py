"""One fitter per steering method: the step map, its provenance, and a never-firing step.

Each :class:`Method` in :data:`STEP_FITTERS` has three functions:

* ``fit_step(m, X, prep, cfg) -> StepFit``: the map of step ``m`` from the training rows
  ``X`` (float64, ``[n_train, d]``) and the prepared tails; the gate is fitted by the driver;
* ``provenance(cfg, per_step) -> dict``: ``provenance.solver`` of the manifest;
* ``disabled_tensors(m, d, cfg, plan_kind) -> dict``: the map tensors of a step the user did not
  select (the driver adds a gate that never fires).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ..reference import builder
from .baselines import fit_ridge, mean_difference, regression_target
from .config import FitConfig
from .step_tensors import dimas_step_tensors, placeholder_plan, plan_tensors
from .transport import solve

if TYPE_CHECKING:
    from .fitter import Prepared

__all__ = ["STEP_FITTERS", "Method", "StepFit"]


@dataclass
class StepFit:
    """The map tensors of one step, its per-step provenance and the sample counts."""

    tensors: dict
    info: dict = field(default_factory=dict)
    n_source: int = 0
    n_target: int = 0


# ---------------------------------------------------------------- DiMaS (spec §6.2)
def fit_dimas_step(m: int, X: np.ndarray, prep: Prepared, cfg: FitConfig) -> StepFit:
    """Optimal transport from the high to the low tail (the authors' orientation), transposed
    for ``increase``; the images are the plan's barycentric projection."""
    res = solve(cfg.solver.name, X[prep.ot_high], X[prep.ot_low], prep.solver_params)
    if cfg.direction == "decrease":
        plan, src, tgt = res.plan, X[prep.ot_high], X[prep.ot_low]
    else:
        plan, src, tgt = res.plan.transpose(), X[prep.ot_low], X[prep.ot_high]
    t, _ = dimas_step_tensors(
        m, src, plan, tgt, store_plan=cfg.storage.plan, store_targets=cfg.storage.store_targets, dtype=cfg.storage.dtype
    )
    info = {k: v for k, v in res.info.items() if k not in ("solver", "params")}
    return StepFit(t, info, len(src), len(tgt))


def dimas_provenance(cfg: FitConfig, per_step: list[dict]) -> dict:
    return {
        "name": cfg.solver.name,
        "params": cfg.solver_params(),
        "iterations": [s.get("iterations") for s in per_step],
        "converged": all(bool(s.get("converged")) for s in per_step),
        "marginal_error": max(float(s.get("marginal_error", 0.0)) for s in per_step),
        "orientation": "solved with the high tail as rows, low tail as columns"
        + ("" if cfg.direction == "decrease" else "; plan transposed (column normalisation)"),
        "per_step": per_step,
    }


def dimas_disabled_tensors(m: int, d: int, cfg: FitConfig, plan_kind: str) -> dict:
    z = np.zeros((1, d))
    t = builder.dimas_tensors(m, z, z, z if cfg.storage.store_targets else None, dtype=cfg.storage.dtype)
    if plan_kind != "none":
        t |= plan_tensors(m, placeholder_plan(plan_kind))
    return t


# ---------------------------------------------------------------- mean difference (spec §6.3)
def fit_mean_difference_step(m: int, X: np.ndarray, prep: Prepared, cfg: FitConfig) -> StepFit:
    shift = mean_difference(X[prep.src_idx], X[prep.tgt_idx])
    t = builder.mean_difference_tensors(m, shift)
    return StepFit(t, {"shift_norm": float(np.linalg.norm(shift))}, len(prep.src_idx), len(prep.tgt_idx))


def mean_difference_provenance(cfg: FitConfig, per_step: list[dict]) -> dict:
    return {"name": "mean-difference", "params": {}, "per_step": per_step}


def mean_difference_disabled_tensors(m: int, d: int, cfg: FitConfig, plan_kind: str) -> dict:
    return builder.mean_difference_tensors(m, np.zeros(d))


# ---------------------------------------------------------------- regression (spec §6.4)
def fit_regression_step(m: int, X: np.ndarray, prep: Prepared, cfg: FitConfig) -> StepFit:
    """Ridge phi_hat(h) on all training rows; the target s* is the far tail's threshold."""
    phi = prep.phi
    w, b = fit_ridge(X, phi, alpha=cfg.ridge.alpha, standardize=cfg.ridge.standardize)
    s_star = regression_target(cfg.direction, prep.tails.q_low, prep.tails.q_high)
    t = builder.regression_tensors(m, w, b, s_star)
    pred = X @ w + b
    ss = float(np.sum((phi - phi.mean()) ** 2))
    r2 = 1.0 - float(np.sum((phi - pred) ** 2)) / ss if ss > 0 else None
    return StepFit(t, {"r2_train": r2}, len(prep.src_idx), len(prep.tgt_idx))


def regression_provenance(cfg: FitConfig, per_step: list[dict]) -> dict:
    params = {
        "alpha": cfg.ridge.alpha,
        "standardize": cfg.ridge.standardize,
        "fit_on": "all training rows",
        "s_star": "q_low" if cfg.direction == "decrease" else "q_high",
    }
    return {"name": "ridge", "params": params, "per_step": per_step}


def regression_disabled_tensors(m: int, d: int, cfg: FitConfig, plan_kind: str) -> dict:
    e0 = np.zeros(d)
    e0[0] = 1.0
    return builder.regression_tensors(m, e0, 0.0, 0.0)


@dataclass(frozen=True)
class Method:
    fit_step: Callable[..., StepFit]
    provenance: Callable[[FitConfig, list], dict]
    disabled_tensors: Callable[..., dict]


#: method name (manifest ``method``) -> its fitter
STEP_FITTERS = {
    "dimas": Method(fit_dimas_step, dimas_provenance, dimas_disabled_tensors),
    "mean-difference": Method(fit_mean_difference_step, mean_difference_provenance, mean_difference_disabled_tensors),
    "regression": Method(fit_regression_step, regression_provenance, regression_disabled_tensors),
}
