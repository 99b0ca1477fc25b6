"""Behavioural features phi(action) -> scalar, as in DiMaS §3.2.

Actions are arrays ``[N, A]`` whose first three columns are the end-effector
displacement (dx, dy, dz) (LIBERO / LeRobot convention, gripper last).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from .errors import ExportError

__all__ = ["Feature", "FEATURES", "register_feature", "resolve_feature", "speed", "z_displacement"]


def speed(action: np.ndarray) -> np.ndarray:
    """End-effector speed: ||(dx, dy, dz)|| (paper: ``(action[:, :3]**2).sum(1).sqrt()``)."""
    a = np.asarray(action, dtype=np.float64)
    return np.sqrt(np.sum(a[:, :3] ** 2, axis=1))


def z_displacement(action: np.ndarray) -> np.ndarray:
    """Vertical displacement magnitude |dz| (paper: ``action[:, 2].abs()``)."""
    a = np.asarray(action, dtype=np.float64)
    return np.abs(a[:, 2])


@dataclass(frozen=True)
class Feature:
    name: str
    fn: Callable[[np.ndarray], np.ndarray]
    definition: str | None = None
    min_action_dims: int = 0

    def __call__(self, action: np.ndarray) -> np.ndarray:
        action = np.asarray(action)
        if action.ndim != 2:
            raise ExportError("shape_mismatch", f"action must be 2-D [N, A], got shape {action.shape}")
        if action.shape[1] < self.min_action_dims:
            raise ExportError(
                "shape_mismatch",
                f"feature {self.name!r} needs at least {self.min_action_dims} action dims, "
                f"action has {action.shape[1]}",
            )
        phi = np.asarray(self.fn(action), dtype=np.float64)
        if phi.shape != (action.shape[0],):
            raise ExportError(
                "shape_mismatch",
                f"feature {self.name!r} returned shape {phi.shape}, expected ({action.shape[0]},)",
            )
        bad = ~np.isfinite(phi)
        if bad.any():
            raise ExportError(
                "non_finite_input",
                f"feature {self.name!r} is NaN/Inf for {int(bad.sum())} rows (first row {int(np.argmax(bad))})",
            )
        return phi


FEATURES: dict[str, Feature] = {
    "speed": Feature("speed", speed, "sqrt(dx^2+dy^2+dz^2)", 3),
    "z-displacement": Feature("z-displacement", z_displacement, "abs(dz)", 3),
}


def register_feature(name: str, fn: Callable[[np.ndarray], np.ndarray], definition: str | None = None,
                     min_action_dims: int = 0) -> Feature:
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
            raise ExportError(
                "unknown_feature", f"unknown feature {feature!r}; known: {', '.join(sorted(FEATURES))}"
            )
        return FEATURES[feature]
    if callable(feature):
        name = getattr(feature, "__name__", None) or "custom"
        if name == "<lambda>":
            name = "custom"
        return Feature(name.replace("_", "-"), feature, definition)
    raise ExportError("unknown_feature", f"feature must be a name or a callable, got {type(feature).__name__}")
