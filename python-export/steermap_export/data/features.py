"""Behavioural features phi(action) -> scalar, as in DiMaS §3.2.

Actions are arrays ``[N, A]`` whose first three columns are the end-effector
displacement (dx, dy, dz) (LIBERO / LeRobot convention, gripper last).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..errors import ExportError

__all__ = [
    "EPISODE_FEATURES",
    "FEATURES",
    "Feature",
    "episode_speed",
    "episode_z_displacement",
    "register_feature",
    "resolve_feature",
    "speed",
    "z_displacement",
]


def speed(action: np.ndarray, dtype=np.float64) -> np.ndarray:
    """Per-row end-effector speed: ||(dx, dy, dz)|| (paper: ``(action[:, :3]**2).sum(1).sqrt()``).

    Computed in ``dtype`` (float64 for fitting; the per-episode evaluation keeps the
    recorded float32, see :func:`episode_speed`)."""
    a = np.asarray(action, dtype=dtype)
    return np.sqrt(np.sum(a[:, :3] ** 2, axis=1))


def z_displacement(action: np.ndarray, dtype=np.float64) -> np.ndarray:
    """Per-row vertical displacement magnitude |dz| (paper: ``action[:, 2].abs()``), in ``dtype``."""
    a = np.asarray(action, dtype=dtype)
    return np.abs(a[:, 2])


def episode_speed(actions: np.ndarray) -> float:
    """Per-episode speed (the paper's evaluation): the mean over frames of :func:`speed`,
    in the actions' own float32 precision; NaN for an empty episode."""
    a = np.asarray(actions)
    return float(np.mean(speed(a, dtype=a.dtype))) if len(a) else float("nan")


def episode_z_displacement(actions: np.ndarray) -> float:
    """Per-episode z-displacement (the paper's evaluation): the **sum** over frames of
    :func:`z_displacement` (|dz| accumulated), in the actions' precision; NaN if empty."""
    a = np.asarray(actions)
    return float(np.sum(z_displacement(a, dtype=a.dtype))) if len(a) else float("nan")


#: feature name -> per-episode value (evaluation), next to the per-row :data:`FEATURES` (fitting).
EPISODE_FEATURES = {"speed": episode_speed, "z-displacement": episode_z_displacement}


@dataclass(frozen=True)
class Feature:
    name: str
    fn: Callable[[np.ndarray], np.ndarray]
    definition: str | None = None
    min_action_dims: int = 0

    def __call__(self, action: np.ndarray) -> np.ndarray:
        action = np.asarray(action)
        if action.ndim != 2:
            raise ExportError("input_shape", f"action must be 2-D [N, A], got shape {action.shape}")
        if action.shape[1] < self.min_action_dims:
            raise ExportError(
                "input_shape",
                f"feature {self.name!r} needs at least {self.min_action_dims} action dims, "
                f"action has {action.shape[1]}",
            )
        phi = np.asarray(self.fn(action), dtype=np.float64)
        if phi.shape != (action.shape[0],):
            raise ExportError(
                "input_shape",
                f"feature {self.name!r} returned shape {phi.shape}, expected ({action.shape[0]},)",
            )
        bad = ~np.isfinite(phi)
        if bad.any():
            raise ExportError(
                "input_non_finite",
                f"feature {self.name!r} is NaN/Inf for {int(bad.sum())} rows (first row {int(np.argmax(bad))})",
            )
        return phi


FEATURES: dict[str, Feature] = {
    "speed": Feature("speed", speed, "sqrt(dx^2+dy^2+dz^2)", 3),
    "z-displacement": Feature("z-displacement", z_displacement, "abs(dz)", 3),
}


def register_feature(
    name: str, fn: Callable[[np.ndarray], np.ndarray], definition: str | None = None, min_action_dims: int = 0
) -> Feature:
    """Register a user-defined feature ``fn(action[N, A]) -> phi[N]`` under ``name``."""
    if not isinstance(name, str) or not name:
        raise ExportError("invalid_argument", "feature name must be a non-empty string")
    f = Feature(name, fn, definition, min_action_dims)
    FEATURES[name] = f
    return f


def resolve_feature(feature, definition: str | None = None) -> Feature:
    """``feature`` is a registered name, a :class:`Feature`, or a callable (named after ``__name__``)."""
    if isinstance(feature, Feature):
        return feature
    if isinstance(feature, str):
        if feature not in FEATURES:
            raise ExportError("unknown_feature", f"unknown feature {feature!r}; known: {', '.join(sorted(FEATURES))}")
        return FEATURES[feature]
    if callable(feature):
        name = getattr(feature, "__name__", None) or "custom"
        if name == "<lambda>":
            name = "custom"
        return Feature(name.replace("_", "-"), feature, definition)
    raise ExportError("unknown_feature", f"feature must be a name or a callable, got {type(feature).__name__}")
