"""Discrete optimal transport between the two tails, selectable by name.

All solvers take uniform weights a = 1/n, b = 1/k, squared-Euclidean cost, and
return a :class:`Plan` oriented ``rows x cols`` as solved. DiMaS (and the
authors' code) solve with the HIGH tail as rows and the LOW tail as columns;
:meth:`Plan.transpose` gives the other orientation (the authors' column
normalisation for the low-to-high direction). Images are the barycentric
projection ``Y_i = sum_j P_ij t_j / sum_j P_ij`` (spec §4.4).

The plain names run the native solvers of the ``steermap`` wheel
(``steermap.ot``, Rust crate ``steermap-ot``); the ``pot-`` names run POT, kept
for cross-checks.

=============  =====================================================  ==========
name           call                                                   plan kind
=============  =====================================================  ==========
lowrank        ``steermap.ot.lowrank_sinkhorn`` with POT's parameters  low-rank
               (native reproduction of the paper's solver; the four
               factor products in float32 by default, ``products=
               "float64"`` for POT's arithmetic)
pot-lowrank    ``ot.lowrank.lowrank_sinkhorn(reg=1e-4, numItermax=     low-rank
               5000, rank=min(n, k))`` (the paper's)
emd            ``steermap.ot.emd``: exact; Jonker-Volgenant assignment  sparse
               (n == k), network simplex otherwise
pot-emd        ``ot.emd(numItermax=1e7)`` exact network simplex       sparse
sinkhorn       ``steermap.ot.sinkhorn_with_cost(reg=eps_rel *         dense
               median(C))`` log-domain, eps-scaling, stops on the L1
               marginal error < stopThr
pot-sinkhorn   ``ot.sinkhorn(method="sinkhorn_log", reg=eps_rel *     dense
               median(C))`` (POT's stop: L2 column error < stopThr)
=============  =====================================================  ==========
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from ..errors import ExportError

__all__ = ["Plan", "TransportResult", "SOLVERS", "DEFAULT_PARAMS", "PLAN_KINDS", "solve", "check_solver"]

_LOWRANK_PARAMS = {
    "reg": 1e-4,
    "numItermax": 5000,
    "rank": None,
    "alpha": 1e-10,
    "rescale_cost": True,
    "init": "random",
    "reg_init": 0.1,
    "seed_init": 49,
    "gamma_init": "rescale",
    "stopThr": 1e-7,
}
_SINKHORN_PARAMS = {"eps_rel": 0.01, "scale": "median", "numItermax": 10_000, "stopThr": 1e-9}
DEFAULT_PARAMS = {
    "pot-lowrank": {**_LOWRANK_PARAMS, "dtype": "float64"},
    # float32 factor products: ~2x faster at the paper's rank, images within ~2e-4 of POT's
    # (docs/ot.md); "float64" follows POT's arithmetic to ~1e-13
    "lowrank": {**_LOWRANK_PARAMS, "products": "float32"},
    "emd": {"algorithm": "auto", "numItermax": 100_000_000},
    "pot-emd": {"numItermax": 10_000_000, "numThreads": 1},
    "sinkhorn": {**_SINKHORN_PARAMS, "eps_scaling": 0, "eps_scaling_factor": 4.0},
    "pot-sinkhorn": dict(_SINKHORN_PARAMS),
}
#: The stored plan form of each solver (spec §4.1).
PLAN_KINDS = {
    "pot-lowrank": "low-rank",
    "lowrank": "low-rank",
    "emd": "sparse",
    "pot-emd": "sparse",
    "sinkhorn": "dense",
    "pot-sinkhorn": "dense",
}
SOLVERS = tuple(DEFAULT_PARAMS)


def check_solver(name: str, params: dict | None = None) -> dict:
    """Resolve ``name`` and merge ``params`` over its defaults (unknown names/keys fail fast)."""
    if name not in DEFAULT_PARAMS:
        raise ExportError("unknown_solver", f"unknown solver {name!r}; known: {', '.join(SOLVERS)}")
    merged = dict(DEFAULT_PARAMS[name])
    for k, v in (params or {}).items():
        if k not in merged:
            raise ExportError("unknown_solver", f"solver {name!r} has no parameter {k!r}; known: {sorted(merged)}")
        merged[k] = v
    if name in ("sinkhorn", "pot-sinkhorn"):
        if merged["scale"] not in ("median", "mean", "max", "absolute"):
            raise ExportError(
                "invalid_argument", f"sinkhorn scale must be median|mean|max|absolute, got {merged['scale']!r}"
            )
        if not float(merged["eps_rel"]) > 0:
            raise ExportError("invalid_argument", "sinkhorn eps_rel must be > 0")
    if name == "pot-lowrank" and merged["dtype"] not in ("float64", "float32"):
        raise ExportError("invalid_argument", "pot-lowrank dtype must be float64 or float32")
    if name == "lowrank" and merged["products"] not in ("float64", "float32"):
        raise ExportError(
            "invalid_argument", f"lowrank products must be float64 or float32, got {merged['products']!r}"
        )
    if name in ("lowrank", "pot-lowrank") and merged["rank"] is not None and int(merged["rank"]) < 1:
        raise ExportError("invalid_argument", f"{name} rank must be >= 1")
    if name == "emd" and merged["algorithm"] not in ("auto", "assignment", "network_simplex"):
        raise ExportError("invalid_argument", "emd algorithm must be auto|assignment|network_simplex")
    return merged


@dataclass
class Plan:
    """A transport plan in one of the spec's three stored forms (§4.1)."""

    kind: str  # "dense" | "low-rank" | "sparse"
    shape: tuple
    dense: np.ndarray | None = None
    q: np.ndarray | None = None
    r: np.ndarray | None = None
    g: np.ndarray | None = None
    rows: np.ndarray | None = None
    cols: np.ndarray | None = None
    values: np.ndarray | None = None

    def transpose(self) -> Plan:
        n, k = self.shape
        if self.kind == "dense":
            return Plan("dense", (k, n), dense=np.ascontiguousarray(self.dense.T))
        if self.kind == "low-rank":  # (Q diag(1/g) R^T)^T = R diag(1/g) Q^T
            return Plan("low-rank", (k, n), q=self.r, r=self.q, g=self.g)
        order = np.lexsort((self.rows, self.cols))
        return Plan("sparse", (k, n), rows=self.cols[order], cols=self.rows[order], values=self.values[order])

    def astype(self, dtype) -> Plan:
        c = lambda a: None if a is None else np.ascontiguousarray(a, dtype=dtype)  # noqa: E731
        return Plan(
            self.kind,
            self.shape,
            dense=c(self.dense),
            q=c(self.q),
            r=c(self.r),
            g=c(self.g),
            rows=self.rows,
            cols=self.cols,
            values=c(self.values),
        )

    def matmul(self, T) -> np.ndarray:
        """P @ T in f64 without forming a dense low-rank/sparse plan."""
        T = np.asarray(T, dtype=np.float64)
        if self.kind == "dense":
            return np.asarray(self.dense, dtype=np.float64) @ T
        if self.kind == "low-rank":
            q, r, g = (np.asarray(a, dtype=np.float64) for a in (self.q, self.r, self.g))
            return (q / g) @ (r.T @ T)
        out = np.zeros((self.shape[0], T.shape[1]), dtype=np.float64)
        np.add.at(out, self.rows, np.asarray(self.values, dtype=np.float64)[:, None] * T[self.cols])
        return out

    def row_mass(self) -> np.ndarray:
        return self.matmul(np.ones((self.shape[1], 1)))[:, 0]

    def col_mass(self) -> np.ndarray:
        if self.kind == "dense":  # no transposed copy of an n x m plan
            return np.asarray(self.dense, dtype=np.float64).sum(axis=0)
        return self.transpose().row_mass()

    def barycentric(self, targets) -> np.ndarray:
        """Y_i = sum_j P_ij t_j / sum_j P_ij (f64)."""
        mass = self.row_mass()
        if not np.all(mass > 0):
            i = int(np.argmin(mass > 0))
            raise ExportError("solver_failed", f"transport plan row {i} has no mass; cannot form its image")
        return self.matmul(targets) / mass[:, None]

    def to_dense(self) -> np.ndarray:
        if self.kind == "dense":
            return np.asarray(self.dense, dtype=np.float64)
        if self.kind == "low-rank":
            return (np.asarray(self.q, np.float64) / np.asarray(self.g, np.float64)) @ np.asarray(self.r, np.float64).T
        out = np.zeros(self.shape)
        np.add.at(out, (self.rows, self.cols), np.asarray(self.values, np.float64))
        return out

    def marginal_error(self) -> float:
        """||P 1 - 1/n||_1 + ||P^T 1 - 1/k||_1."""
        n, k = self.shape
        return float(np.abs(self.row_mass() - 1.0 / n).sum() + np.abs(self.col_mass() - 1.0 / k).sum())


@dataclass
class TransportResult:
    plan: Plan
    info: dict = field(default_factory=dict)  # solver, params, iterations, converged, marginal_error, warnings


def _uniform(n):
    return np.full(n, 1.0 / n)


def _solve_lowrank(Xr, Xc, p):
    import ot

    dt = np.float64 if p["dtype"] == "float64" else np.float32
    kw = {k: v for k, v in p.items() if k != "dtype"}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        Q, R, g, log = ot.lowrank.lowrank_sinkhorn(
            X_s=np.asarray(Xr, dtype=dt), X_t=np.asarray(Xc, dtype=dt), log=True, **kw
        )
    msgs = [str(w.message) for w in caught if "converge" in str(w.message).lower()]
    plan = Plan(
        "low-rank",
        (len(Xr), len(Xc)),
        q=np.asarray(Q, np.float64),
        r=np.asarray(R, np.float64),
        g=np.asarray(g, np.float64),
    )
    info = {
        "iterations": 100,  # POT's fixed number of outer mirror-descent iterations
        "inner_not_converged": len(msgs),  # Dykstra calls that hit numItermax
        "converged": len(msgs) == 0,
        "value": float(log["value"]),
        "rank": int(plan.q.shape[1]),
    }
    return plan, info


def _solve_emd(Xr, Xc, p):
    import ot

    M = ot.dist(np.asarray(Xr, np.float64), np.asarray(Xc, np.float64))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        G, log = ot.emd(
            _uniform(len(Xr)),
            _uniform(len(Xc)),
            M,
            numItermax=int(p["numItermax"]),
            log=True,
            numThreads=p["numThreads"],
        )
    msgs = [str(w.message) for w in caught]
    if log.get("warning"):
        msgs.append(str(log["warning"]))
    rows, cols = np.nonzero(G > 0)
    plan = Plan("sparse", G.shape, rows=rows.astype(np.int64), cols=cols.astype(np.int64), values=G[rows, cols])
    info = {
        "iterations": None,
        "result_code": int(log.get("result_code", -1)),
        "converged": int(log.get("result_code", -1)) == 1 and not msgs,
        "cost": float(log["cost"]),
        "nonzeros": int(len(rows)),
    }
    if msgs:
        info["warnings"] = msgs[:5]
    return plan, info


def _solve_sinkhorn(Xr, Xc, p):
    import ot

    M = ot.dist(np.asarray(Xr, np.float64), np.asarray(Xc, np.float64))
    reg = _reg_from_scale(M, p)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        G, log = ot.sinkhorn(
            _uniform(len(Xr)),
            _uniform(len(Xc)),
            M,
            reg,
            method="sinkhorn_log",
            numItermax=int(p["numItermax"]),
            stopThr=float(p["stopThr"]),
            log=True,
        )
    msgs = [str(w.message) for w in caught]
    if not np.all(np.isfinite(G)):
        raise ExportError("solver_failed", "sinkhorn produced a non-finite plan")
    plan = Plan("dense", G.shape, dense=np.asarray(G, np.float64))
    errs = log.get("err") or [float("nan")]
    info = {
        "iterations": int(log.get("niter", -1)) + 1,
        "converged": not any("converge" in m.lower() for m in msgs),
        "reg": reg,
        "stop_error": float(errs[-1]),
    }
    if msgs:
        info["warnings"] = msgs[:5]
    return plan, info


def _native_ot():
    try:
        from steermap import ot as native
    except ImportError as e:  # the wheel is a dependency; a broken install is a clear error
        raise ExportError("solver_failed", f"native solvers need the steermap wheel (steermap.ot): {e}") from e
    return native


def _native_call(fn, *args, **kw):
    import steermap

    try:
        return fn(*args, **kw)
    except steermap.SteermapError as e:
        code = e.code if e.code in ("invalid_argument", "solver_failed") else "solver_failed"
        raise ExportError(code, f"native solver: {e}") from e


def _reg_from_scale(M, p, median=np.median):
    scale = {"median": median, "mean": np.mean, "max": np.max, "absolute": lambda _m: 1.0}[p["scale"]](M)
    reg = float(p["eps_rel"]) * float(scale)
    if not reg > 0:
        raise ExportError("solver_failed", f"sinkhorn regularisation {reg} is not positive (all costs zero?)")
    return reg


def _solve_native_emd(Xr, Xc, p):
    native = _native_ot()
    res = _native_call(native.emd, Xr, Xc, algorithm=str(p["algorithm"]), max_iter=int(p["numItermax"]))
    plan = Plan(
        "sparse",
        res.shape,
        rows=np.asarray(res.rows, np.int64),
        cols=np.asarray(res.cols, np.int64),
        values=np.asarray(res.values, np.float64),
    )
    info = {
        "iterations": int(res.info["iterations"]),
        "algorithm": str(res.info["algorithm"]),
        "converged": bool(res.info["converged"]),
        "cost": float(res.cost),
        "max_dual_violation": float(res.info["max_dual_violation"]),
        "nonzeros": int(len(res.rows)),
    }
    return plan, info


def _solve_native_sinkhorn(Xr, Xc, p):
    native = _native_ot()
    M = _native_call(native.sqeuclidean_cost, Xr, Xc)
    # numpy.median's value, by a parallel selection instead of partitioning a copy of M
    median = getattr(native, "median", np.median)
    reg = _reg_from_scale(M, p, median=lambda m: _native_call(median, m))
    res = _native_call(
        native.sinkhorn_with_cost,
        M,
        reg,
        stop_thr=float(p["stopThr"]),
        max_iter=int(p["numItermax"]),
        eps_scaling=int(p["eps_scaling"]),
        eps_scaling_factor=float(p["eps_scaling_factor"]),
    )
    plan = Plan("dense", res.plan.shape, dense=np.asarray(res.plan, np.float64))
    info = {
        "iterations": int(res.info["iterations"]),
        "final_iterations": int(res.info["final_iterations"]),
        "converged": bool(res.info["converged"]),
        "reg": reg,
        "stop_error": float(res.info["marginal_error"]),
    }
    return plan, info


def _solve_native_lowrank(Xr, Xc, p):
    native = _native_ot()
    if not hasattr(native, "lowrank_sinkhorn"):
        raise ExportError("solver_failed", "this steermap build has no native lowrank_sinkhorn; use pot-lowrank")
    Q, R, g, log = _native_call(
        native.lowrank_sinkhorn,
        np.asarray(Xr, np.float64),
        np.asarray(Xc, np.float64),
        log=True,
        warn=False,
        **p,
    )
    plan = Plan(
        "low-rank",
        (len(Xr), len(Xc)),
        q=np.asarray(Q, np.float64),
        r=np.asarray(R, np.float64),
        g=np.asarray(g, np.float64),
    )
    inner = [int(k) for k in log.get("inner_iterations", [])]
    info = {
        "iterations": len(inner) if inner else None,  # outer mirror-descent steps (POT: 100)
        "inner_iterations": int(sum(inner)),  # Dykstra iterations over all steps
        "inner_not_converged": int(sum(k >= int(p["numItermax"]) for k in inner)),
        "converged": bool(log.get("converged", False)),
        "value": float(log["value"]) if "value" in log else None,
        "rank": int(plan.q.shape[1]),
    }
    return plan, info


_IMPL = {
    "pot-lowrank": _solve_lowrank,
    "lowrank": _solve_native_lowrank,
    "emd": _solve_native_emd,
    "pot-emd": _solve_emd,
    "sinkhorn": _solve_native_sinkhorn,
    "pot-sinkhorn": _solve_sinkhorn,
}


def solve(name: str, X_rows, X_cols, params: dict | None = None) -> TransportResult:
    """Solve OT between ``X_rows`` (n x d) and ``X_cols`` (k x d) with solver ``name``."""
    p = check_solver(name, params)
    Xr, Xc = np.asarray(X_rows), np.asarray(X_cols)
    if Xr.ndim != 2 or Xc.ndim != 2 or Xr.shape[1] != Xc.shape[1] or len(Xr) == 0 or len(Xc) == 0:
        raise ExportError("input_shape", f"transport needs [n, d] and [k, d] samples, got {Xr.shape}, {Xc.shape}")
    plan, info = _IMPL[name](Xr, Xc, p)
    info = {"solver": name, "params": p, **info, "marginal_error": plan.marginal_error()}
    return TransportResult(plan, info)
