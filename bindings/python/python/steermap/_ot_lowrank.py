"""Native low-rank Sinkhorn with POT's interface: :func:`lowrank_sinkhorn` (re-exported as
``steermap.ot.lowrank_sinkhorn``) and :func:`lowrank_barycentric`.

``lowrank_sinkhorn`` takes POT's ``ot.lowrank.lowrank_sinkhorn`` arguments with POT's defaults
and runs the same algorithm (Scetbon, Cuturi & Peyré 2021, as POT 0.9.5+ implements it) in Rust:
the factorised squared-Euclidean cost, the same initialisation, POT's 100 mirror-descent steps
with the same step size, and in each LR-Dykstra with POT's stopping rule (``stopThr`` on the L1
row-marginal error, at most ``numItermax`` iterations). The paper's parameters (DiMaS) are
``reg=1e-4, numItermax=5000, rank=None, alpha=1e-10, rescale_cost=True, init="random",
seed_init=49, gamma_init="rescale", stopThr=1e-7``.

Initialisation: ``init="random"`` draws here with numpy exactly as POT does
(``RandomState(seed_init)``: ``g``, then ``Q``, then ``R``, each ``|randn| + 1`` normalised), so the
starting point is POT's bit for bit; ``init="deterministic"`` is computed natively; ``init="kmeans"``
uses scikit-learn's ``KMeans`` and POT's ``ot.sinkhorn`` as POT does (both must be installed).
``init="native-random"`` uses the crate's own documented generator (SplitMix64 + Box-Muller)
instead of numpy. Results differ from POT's only by floating-point summation order (the problem
is ill-conditioned at small ``reg``, so factors can differ visibly while the plans' barycentric
images agree closely; see the tests).

Errors: :class:`steermap.SteermapError` with ``.code`` ``"invalid_argument"`` (bad shapes, values
or parameters) or ``"solver_failed"`` (numerical breakdown, where POT would return NaN); arrays
that cannot be read as float64 raise ``TypeError``/``ValueError``.
"""

from __future__ import annotations

import warnings

import numpy as np

from . import _native
from ._errors import SteermapError

__all__ = ["lowrank_barycentric", "lowrank_sinkhorn"]

# The native solver's limit on one n x rank matrix (steermap_ot::lowrank::MAX_MATRIX_ELEMENTS),
# checked here too before the random draws are made.
_MAX_MATRIX_ELEMENTS = 1 << 27


def _cloud(x, name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim != 2:
        raise ValueError(f"{name} must be a 2-D array (samples x dim), got shape {arr.shape}")
    return np.ascontiguousarray(arr)


def _weights(w, n: int, name: str) -> np.ndarray:
    if w is None:
        return np.full(n, 1.0 / n)
    arr = np.ascontiguousarray(np.asarray(w, dtype=np.float64))
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array of weights, got shape {arr.shape}")
    return arr


def _numpy_random_init(a: np.ndarray, b: np.ndarray, rank: int, seed):
    """POT's ``init="random"`` (``_init_lr_sinkhorn``), same generator and draw order."""
    rng = np.random.RandomState(seed)
    g = np.abs(rng.randn(rank)) + 1
    g = g / np.sum(g)
    q = np.abs(rng.randn(len(a), rank)) + 1
    q = (q.T * (a / np.sum(q, axis=1))).T
    r = np.abs(rng.randn(len(b), rank)) + 1
    r = (r.T * (b / np.sum(r, axis=1))).T
    return np.ascontiguousarray(q), np.ascontiguousarray(r), g


def _kmeans_init(X_s, X_t, a, b, rank: int, reg_init: float, seed):
    """POT's ``init="kmeans"``: k-means centres, then an entropic coupling to them."""
    try:
        import ot
        import sklearn.cluster
    except ImportError as e:  # pragma: no cover - both are installed where it is tested
        raise SteermapError("invalid_argument", f"init='kmeans' needs scikit-learn and POT: {e}") from e
    g = np.ones(rank) / rank

    def side(X, w):
        centres = sklearn.cluster.KMeans(n_clusters=rank, random_state=seed, n_init="auto").fit(X).cluster_centers_
        cost = ot.dist(X, centres)
        cost = cost / np.max(cost)
        return np.ascontiguousarray(ot.sinkhorn(w, g, cost, reg=reg_init, numItermax=10000, stopThr=1e-3))

    return side(X_s, a), side(X_t, b), g


def lowrank_sinkhorn(
    X_s,
    X_t,
    a=None,
    b=None,
    reg=0,
    rank=None,
    alpha=1e-10,
    rescale_cost=True,
    init="random",
    reg_init=1e-1,
    seed_init=49,
    gamma_init="rescale",
    numItermax=2000,
    stopThr=1e-7,
    warn=True,
    log=False,
    threads=0,
    products="float64",
):
    """Low-rank entropic OT between ``X_s`` and ``X_t`` (squared-Euclidean cost), as POT's
    ``ot.lowrank.lowrank_sinkhorn``; the plan is ``Q @ diag(1/g) @ R.T`` (never formed).

    Returns ``(Q, R, g)``, or ``(Q, R, g, log)`` with ``log=True``: ``log`` has POT's ``value`` and
    ``value_linear`` (no ``lazy_plan``), and ``inner_iterations`` (Dykstra iterations of each of
    the 100 outer steps), ``converged`` (every Dykstra stopped on ``stopThr`` before
    ``numItermax``), ``dykstra_error``, ``marginal_error`` (``|P1 - a|_1 + |P^T 1 - b|_1``) and
    ``rank``. ``warn`` warns, as POT does, when a Dykstra call hit ``numItermax``. ``threads``
    (0: all cores) does not change the result.

    ``products`` (not a POT parameter): ``"float64"`` (POT's arithmetic) or ``"float32"``: the
    four factor products of each outer step (the dominant cost) in float32, about twice as fast,
    everything else in float64; images then differ from POT's by the products' rounding
    (docs/ot.md gives the measured differences).
    """
    if products not in ("float64", "float32"):
        raise ValueError(f"products must be 'float64' or 'float32', got {products!r}")
    X_s = _cloud(X_s, "X_s")
    X_t = _cloud(X_t, "X_t")
    ns, nt = len(X_s), len(X_t)
    if ns == 0 or nt == 0:
        raise SteermapError("invalid_argument", f"X_s and X_t must have samples, got {ns} and {nt}")
    a = _weights(a, ns, "a")
    b = _weights(b, nt, "b")
    r = min(ns, nt) if rank is None else min(ns, nt, int(rank))
    if r <= 0:
        raise SteermapError("invalid_argument", f"rank must be >= 1, got {rank}")
    if max(ns, nt) * r > _MAX_MATRIX_ELEMENTS:
        raise SteermapError(
            "invalid_argument", f"the factors would have {max(ns, nt)} x {r} entries, over {_MAX_MATRIX_ELEMENTS}"
        )
    common = dict(
        reg=float(reg),
        rank=r,
        alpha=float(alpha),
        rescale_cost=bool(rescale_cost),
        gamma_init=gamma_init,
        num_iter_max=int(numItermax),
        stop_thr=float(stopThr),
        threads=int(threads),
        products=products,
    )
    if init == "random":
        if a.shape != (ns,) or b.shape != (nt,):
            raise SteermapError("invalid_argument", f"a, b must have {ns} and {nt} weights")
        q0, r0, g0 = _numpy_random_init(a, b, r, seed_init)
        out = _native.ot_lowrank_sinkhorn(X_s, X_t, a, b, init="given", q0=q0, r0=r0, g0=g0, **common)
    elif init == "kmeans":
        q0, r0, g0 = _kmeans_init(X_s, X_t, a, b, r, reg_init, seed_init)
        out = _native.ot_lowrank_sinkhorn(X_s, X_t, a, b, init="given", q0=q0, r0=r0, g0=g0, **common)
    elif init == "deterministic":
        out = _native.ot_lowrank_sinkhorn(X_s, X_t, a, b, init="deterministic", **common)
    elif init == "native-random":
        out = _native.ot_lowrank_sinkhorn(X_s, X_t, a, b, init="random", seed=int(seed_init), **common)
    else:
        raise ValueError(f"init must be 'random', 'deterministic', 'kmeans' or 'native-random', got {init!r}")
    if warn and not out["converged"]:
        hit = int(np.sum(out["inner_iterations"] >= int(numItermax)))
        warnings.warn(
            f"Dykstra did not converge ({hit} of {len(out['inner_iterations'])} outer steps hit numItermax). "
            "You might want to increase the number of iterations `numItermax`",
            stacklevel=2,
        )
    Q, R, g = out.pop("Q"), out.pop("R"), out.pop("g")
    if log:
        return Q, R, g, out
    return Q, R, g


def lowrank_barycentric(Q, R, g, X_t, threads=0) -> np.ndarray:
    """Barycentric images ``(P @ X_t) / (P @ 1)`` of the source points under the factored plan
    ``P = Q @ diag(1/g) @ R.T``, computed as ``(Q / g) @ (R.T @ X_t)`` without forming ``P``."""
    Q = _cloud(Q, "Q")
    R = _cloud(R, "R")
    X_t = _cloud(X_t, "X_t")
    g = np.ascontiguousarray(np.asarray(g, dtype=np.float64))
    if g.ndim != 1:
        raise ValueError(f"g must be 1-D, got shape {g.shape}")
    if len(R) != len(X_t):
        raise SteermapError("invalid_argument", f"R has {len(R)} rows and X_t {len(X_t)}")
    return _native.ot_lowrank_barycentric(Q, R, g, X_t, threads=int(threads))
