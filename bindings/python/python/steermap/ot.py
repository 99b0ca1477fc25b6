"""Native optimal-transport solvers (the Rust crate ``steermap-ot``), for fitting artifacts.

    from steermap import ot

    C = ot.sqeuclidean_cost(xs, xt)                  # (n, m) float64, by GEMM
    ot.median(C)                                     # == numpy.median(C), by selection
    res = ot.emd(xs, xt)                             # exact OT, sparse plan
    res.rows, res.cols, res.values, res.cost, res.info
    sk = ot.sinkhorn(xs, xt, reg=0.5)                # log-domain Sinkhorn, dense plan
    Y = ot.barycentric_images(res, xt)               # Y_i = sum_j P_ij t_j / sum_j P_ij
    gate = ot.fit_linear_svm_gate(X, y, folds)       # linear SVM + Platt, scikit-learn's gate

Inputs are converted to C-contiguous float64 (``numpy.ascontiguousarray``); outputs are float64
(indices int64). ``a`` and ``b`` default to uniform weights; given weights must be finite,
non-negative, with equal total mass to 1e-6 relative (``b`` is then rescaled to the mass of
``a``, as POT does). The GIL is released while a solver runs; ``threads=0`` uses every core (or
``$STEERMAP_NUM_THREADS`` when set) and results do not depend on the thread count.

Exactness of :func:`emd`: uniform weights with ``n == m`` are solved as an assignment
(Jonker-Volgenant shortest augmenting paths), anything else by a network simplex. Both return
dual potentials ``u``, ``v``; ``info["max_dual_violation"]`` is ``max(0, -min_ij (C_ij - u_i -
v_j))`` recomputed over every entry, so ``cost - dual_value <= max_dual_violation * mass`` is a
certificate of optimality for the float64 costs.

Errors: :class:`steermap.SteermapError` with ``.code`` (``invalid_argument`` for bad shapes,
non-finite values, bad weights or parameters; ``solver_failed`` when a solver breaks down);
``TypeError``/``ValueError`` for arguments that are not arrays of numbers.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from . import _native
from ._ot_gate import LinearSvmGate, fit_linear_svm_gate  # the exporter's gate (SVM + Platt)
from ._ot_lowrank import lowrank_barycentric, lowrank_sinkhorn  # POT's interface, native solver

__all__ = [
    "EmdResult",
    "LinearSvmGate",
    "SinkhornResult",
    "barycentric_images",
    "emd",
    "emd_with_cost",
    "fit_linear_svm_gate",
    "lowrank_barycentric",
    "lowrank_sinkhorn",
    "median",
    "sinkhorn",
    "sinkhorn_with_cost",
    "sqeuclidean_cost",
]


class EmdResult(NamedTuple):
    """Exact plan in COO form (sorted by row, positive values only), its cost and solver info."""

    rows: np.ndarray
    cols: np.ndarray
    values: np.ndarray
    shape: tuple[int, int]
    cost: float
    info: dict[str, Any]


class SinkhornResult(NamedTuple):
    """Dense entropic plan and solver info (iterations, converged, marginal_error, f, g, reg)."""

    plan: np.ndarray
    info: dict[str, Any]


def _matrix(name: str, x) -> np.ndarray:
    arr = np.ascontiguousarray(x, dtype=np.float64)
    if arr.ndim != 2:
        raise ValueError(f"{name} must be a 2-D array, got shape {arr.shape}")
    return arr


def _weights(name: str, w) -> np.ndarray | None:
    if w is None:
        return None
    arr = np.ascontiguousarray(w, dtype=np.float64)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array, got shape {arr.shape}")
    return arr


def sqeuclidean_cost(xs, xt, *, threads: int = 0) -> np.ndarray:
    """``C_ij = |xs_i - xt_j|^2`` as ``|xs_i|^2 + |xt_j|^2 - 2 xs_i . xt_j`` (GEMM), clamped at 0."""
    return _native.ot_sqeuclidean_cost(_matrix("xs", xs), _matrix("xt", xt), int(threads))


def median(x, *, threads: int = 0) -> float:
    """``numpy.median(x)`` (all entries, any shape), bit for bit, by a parallel selection.

    One pass brackets the median between two order statistics of a strided sample and selects
    it among the few entries inside, instead of numpy's partition of a full copy. Any NaN gives
    NaN; an empty array is an ``invalid_argument`` error.
    """
    arr = np.ascontiguousarray(x, dtype=np.float64).reshape(-1)
    return float(_native.ot_median(arr, int(threads)))


def emd_with_cost(M, a=None, b=None, *, algorithm: str = "auto", max_iter: int = 100_000_000) -> EmdResult:
    """Exact OT for the cost matrix ``M`` (n, m).

    ``algorithm``: ``"auto"`` (assignment for uniform weights and ``n == m``, else network
    simplex), ``"assignment"`` or ``"network_simplex"``. ``max_iter`` caps network-simplex pivots
    (``info["converged"]`` is False when it stopped the solver). ``info`` holds ``cost``,
    ``dual_value``, ``max_dual_violation``, ``u``, ``v``, ``algorithm``, ``iterations``,
    ``converged``, ``b_rescaled_by``.
    """
    M = _matrix("M", M)
    rows, cols, values, info = _native.ot_emd(M, _weights("a", a), _weights("b", b), str(algorithm), int(max_iter))
    return EmdResult(rows, cols, values, (M.shape[0], M.shape[1]), float(info["cost"]), info)


def emd(xs, xt, a=None, b=None, *, algorithm: str = "auto", max_iter: int = 100_000_000, threads: int = 0) -> EmdResult:
    """Exact OT between samples ``xs`` (n, d) and ``xt`` (m, d), squared-Euclidean cost.

    Same as ``emd_with_cost(sqeuclidean_cost(xs, xt), a, b, ...)``.
    """
    return emd_with_cost(sqeuclidean_cost(xs, xt, threads=threads), a, b, algorithm=algorithm, max_iter=max_iter)


def sinkhorn_with_cost(
    M,
    reg: float,
    a=None,
    b=None,
    *,
    stop_thr: float = 1e-9,
    max_iter: int = 10_000,
    eps_scaling: int = 0,
    eps_scaling_factor: float = 4.0,
    threads: int = 0,
) -> SinkhornResult:
    """Log-domain Sinkhorn for the cost ``M`` with regularisation ``reg`` (cost units).

    The plan is ``P_ij = exp((f_i + g_j - M_ij) / reg)``, the fixed point of POT's
    ``ot.sinkhorn(a, b, M, reg, method="sinkhorn_log")``. ε-scaling runs ``eps_scaling`` warm-up
    levels ``reg * eps_scaling_factor**k`` (k = eps_scaling..1) first. Stops at the target
    ``reg`` when ``||P 1 - a||_1 + ||P^T 1 - b||_1 < stop_thr``; ``max_iter`` is the iteration
    budget over all levels. ``info``: ``iterations``, ``final_iterations``, ``converged``,
    ``marginal_error`` (of the returned plan), ``rescued_passes``, ``reg``, ``f``, ``g``.
    """
    M = _matrix("M", M)
    plan, info = _native.ot_sinkhorn(
        M,
        _weights("a", a),
        _weights("b", b),
        float(reg),
        float(stop_thr),
        int(max_iter),
        int(eps_scaling),
        float(eps_scaling_factor),
        int(threads),
    )
    return SinkhornResult(plan, info)


def sinkhorn(xs, xt, reg: float, a=None, b=None, **options) -> SinkhornResult:
    """Log-domain Sinkhorn between samples ``xs`` and ``xt``, squared-Euclidean cost.

    Same as ``sinkhorn_with_cost(sqeuclidean_cost(xs, xt), reg, a, b, **options)``.
    """
    threads = int(options.get("threads", 0))
    return sinkhorn_with_cost(sqeuclidean_cost(xs, xt, threads=threads), reg, a, b, **options)


def barycentric_images(plan, targets, *, threads: int = 0) -> np.ndarray:
    """``Y_i = sum_j P_ij t_j / sum_j P_ij`` for a plan and targets (m, d).

    ``plan``: an :class:`EmdResult` (sparse), a :class:`SinkhornResult` or a dense (n, m) array.
    A row without mass is a ``solver_failed`` error.
    """
    targets = _matrix("targets", targets)
    if isinstance(plan, EmdResult):
        return _native.ot_barycentric_sparse(
            np.ascontiguousarray(plan.rows, dtype=np.int64),
            np.ascontiguousarray(plan.cols, dtype=np.int64),
            np.ascontiguousarray(plan.values, dtype=np.float64),
            (int(plan.shape[0]), int(plan.shape[1])),
            targets,
        )
    dense = plan.plan if isinstance(plan, SinkhornResult) else plan
    return _native.ot_barycentric_dense(_matrix("plan", dense), targets, int(threads))
