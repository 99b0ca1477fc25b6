"""Deep validation (spec §4.4): images equal the barycentric projection of the stored plan.

Memory stays proportional to the tensors actually stored: a low-rank plan is never expanded to
its dense ``n x k`` form (``B = (Q diag(1/g)) (Rᵀ T) / mass``, as the Rust core computes it), and
source rows are processed in blocks, so no ``n x k`` or ``nnz x d`` temporary is built.
"""

from __future__ import annotations

import numpy as np

from .artifact import Artifact
from .errors import ErrorCode, SteermapError
from .halfprec import BF16Array, bf16_bits_to_f32

EPSILON = {"F32": 1e-4, "F16": 1e-3, "BF16": 8e-3}

#: f64 elements per row-block temporary (about 8 MiB).
_BLOCK_ELEMENTS = 1 << 20


def _rows_f64(value, lo: int, hi: int) -> np.ndarray:
    """Rows ``lo:hi`` of a stored tensor in f64 (exact for F16/BF16/F32)."""
    if isinstance(value, BF16Array):
        return bf16_bits_to_f32(value.bits[lo:hi]).astype(np.float64)
    return np.asarray(value)[lo:hi].astype(np.float64)


def _all_f64(value) -> np.ndarray:
    if isinstance(value, BF16Array):
        return bf16_bits_to_f32(value.bits).astype(np.float64)
    return np.asarray(value).astype(np.float64)


def _block_rows(width: int) -> int:
    return max(1, _BLOCK_ELEMENTS // max(1, width))


def _step_blocks(artifact: Artifact, m: int):
    """Yield ``(lo, hi, B[lo:hi])``: the barycentric projection of step ``m`` by row block, in f64."""
    plan = artifact.manifest["map"]["plan"]
    p = f"steps.{m}."
    tensors = artifact.tensors
    t = _all_f64(tensors[p + "target"])
    k, d = t.shape
    n = tensors[p + "source"].shape[0]
    if plan == "dense":
        P = np.asarray(tensors[p + "plan.dense"])
        step = _block_rows(max(k, d))
        for lo in range(0, n, step):
            hi = min(n, lo + step)
            pb = P[lo:hi].astype(np.float64)
            yield lo, hi, (pb @ t) / pb.sum(axis=1)[:, None]
    elif plan == "low-rank":
        # P = Q diag(1/g) Rᵀ, never formed: P T = (Q/g) (Rᵀ T), row mass = (Q/g) (Rᵀ 1).
        r = _all_f64(tensors[p + "plan.r"])
        g = _all_f64(tensors[p + "plan.g"])
        w = r.T @ t  # rank x d
        col = r.sum(axis=0)  # rank
        del r
        Q = np.asarray(tensors[p + "plan.q"])
        step = _block_rows(max(g.shape[0], d))
        for lo in range(0, n, step):
            hi = min(n, lo + step)
            qg = Q[lo:hi].astype(np.float64) / g
            yield lo, hi, (qg @ w) / (qg @ col)[:, None]
    elif plan == "sparse":
        rows = np.asarray(tensors[p + "plan.rows"]).astype(np.int64)
        cols = np.asarray(tensors[p + "plan.cols"]).astype(np.int64)
        vals = _all_f64(tensors[p + "plan.values"])
        num = np.zeros((n, d), dtype=np.float64)
        mass = np.zeros(n, dtype=np.float64)
        # accumulate in entry order, a chunk of entries at a time (no nnz x d temporary)
        step = _block_rows(d)
        for lo in range(0, rows.shape[0], step):
            hi = lo + step
            np.add.at(num, rows[lo:hi], vals[lo:hi, None] * t[cols[lo:hi]])
        np.add.at(mass, rows, vals)
        yield 0, n, num / mass[:, None]
    else:
        raise AssertionError(plan)


def barycentric_projection(artifact: Artifact, m: int) -> np.ndarray:
    """B_i = Σ_j P_ij t_j / Σ_j P_ij for step ``m``, in f64 (an ``n x d`` array)."""
    blocks = [b for _, _, b in _step_blocks(artifact, m)]
    if not blocks:
        d = artifact.tensors[f"steps.{m}.target"].shape[1]
        return np.zeros((0, d), dtype=np.float64)
    return np.concatenate(blocks, axis=0)


def validate_deep(artifact: Artifact) -> None:
    """§4.4 on a decoded artifact; raises SteermapError('image_mismatch', ...).

    The message names the element with the largest excess error (the first non-finite one if any).
    """
    man = artifact.manifest
    if man["method"] != "dimas":
        return
    mp = man["map"]
    if mp["plan"] == "none" or not mp["target_samples"]:
        return
    for m in range(man["target"]["num_steps"]):
        name = f"steps.{m}.image"
        eps = EPSILON[artifact.dtype(name)]
        image = artifact.tensors[name]
        worst = None  # (excess, i, j, y, b)
        for lo, hi, B in _step_blocks(artifact, m):
            Y = _rows_f64(image, lo, hi)
            err = np.abs(Y - B) - eps * (1.0 + np.abs(B))
            if (err > 0).any() or not np.isfinite(err).all():
                e = np.where(np.isfinite(err), err, np.inf)
                i, j = np.unravel_index(int(np.nanargmax(e)), e.shape)
                if worst is None or e[i, j] > worst[0]:
                    worst = (float(e[i, j]), lo + int(i), int(j), float(Y[i, j]), float(B[i, j]))
        if worst is not None:
            _, i, j, y, b = worst
            raise SteermapError(
                ErrorCode.IMAGE_MISMATCH,
                f"{name}[{i}, {j}] = {y!r}, barycentric projection gives {b!r}",
            )
