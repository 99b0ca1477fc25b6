"""Deep validation (spec §4.4): images equal the barycentric projection of the stored plan."""

from __future__ import annotations

import numpy as np

from .artifact import Artifact
from .errors import ErrorCode, SteermapError

EPSILON = {"F32": 1e-4, "F16": 1e-3, "BF16": 8e-3}


def barycentric_projection(artifact: Artifact, m: int) -> np.ndarray:
    """B_i = Σ_j P_ij t_j / Σ_j P_ij for step ``m``, in f64."""
    plan = artifact.manifest["map"]["plan"]
    p = f"steps.{m}."
    t = artifact.f64(p + "target")
    if plan == "dense":
        P = artifact.f64(p + "plan.dense")
        return (P @ t) / P.sum(axis=1)[:, None]
    if plan == "low-rank":
        q = artifact.f64(p + "plan.q")
        r = artifact.f64(p + "plan.r")
        g = artifact.f64(p + "plan.g")
        P = (q / g) @ r.T
        return (P @ t) / P.sum(axis=1)[:, None]
    if plan == "sparse":
        rows = np.asarray(artifact.tensors[p + "plan.rows"]).astype(np.int64)
        cols = np.asarray(artifact.tensors[p + "plan.cols"]).astype(np.int64)
        vals = artifact.f64(p + "plan.values")
        n = artifact.tensors[p + "source"].shape[0]
        num = np.zeros((n, t.shape[1]), dtype=np.float64)
        mass = np.zeros(n, dtype=np.float64)
        np.add.at(num, rows, vals[:, None] * t[cols])
        np.add.at(mass, rows, vals)
        return num / mass[:, None]
    raise AssertionError(plan)


def validate_deep(artifact: Artifact) -> None:
    """§4.4 on a decoded artifact; raises SteermapError('image_mismatch', ...)."""
    man = artifact.manifest
    if man["method"] != "dimas":
        return
    mp = man["map"]
    if mp["plan"] == "none" or not mp["target_samples"]:
        return
    for m in range(man["target"]["num_steps"]):
        name = f"steps.{m}.image"
        eps = EPSILON[artifact.dtype(name)]
        B = barycentric_projection(artifact, m)
        Y = artifact.f64(name)
        err = np.abs(Y - B) - eps * (1.0 + np.abs(B))
        if (err > 0).any() or not np.isfinite(err).all():
            i, j = np.unravel_index(int(np.nanargmax(np.where(np.isfinite(err), err, np.inf))), err.shape)
            raise SteermapError(
                ErrorCode.IMAGE_MISMATCH,
                f"{name}[{i}, {j}] = {float(Y[i, j])!r}, barycentric projection gives {float(B[i, j])!r}",
            )
