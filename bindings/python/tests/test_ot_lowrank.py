"""The native low-rank Sinkhorn against POT's ``ot.lowrank.lowrank_sinkhorn``.

Same data and parameters on both sides; the native side starts from POT's numpy-drawn random
initialisation (the wrapper draws it as POT does). Checked: barycentric images within 5 % of
POT's (mean relative row difference) at the paper's parameters and two other settings, the
marginal constraints of (Q, R, g), Dykstra iteration counts comparable to POT's, thread-count
independence, and errors. POT's iteration counts are read by wrapping its backend's ``dot``
(each LR-Dykstra iteration makes six ``nx.dot`` calls).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import steermap
from steermap.ot import lowrank_barycentric, lowrank_sinkhorn

ot = pytest.importorskip("ot")

PAPER = dict(
    reg=1e-4,
    numItermax=5000,
    rank=None,
    alpha=1e-10,
    rescale_cost=True,
    init="random",
    reg_init=0.1,
    seed_init=49,
    gamma_init="rescale",
    stopThr=1e-7,
)
SETTINGS = {
    "paper": {},
    "rank8": {"rank": 8},
    "reg1e-2": {"reg": 1e-2, "numItermax": 2000},
}


def clouds(n=140, m=120, d=24, seed=0):
    """Two shifted, anisotropic Gaussian clouds (a source and a target tail)."""
    rng = np.random.default_rng(seed)
    scales = np.linspace(0.3, 2.0, d)
    xs = rng.normal(size=(n, d)) * scales
    xt = rng.normal(size=(m, d)) * scales[::-1] + 1.5
    return xs, xt


class _CountingBackend:
    """Delegates to POT's backend, counting ``dot`` calls."""

    def __init__(self, nx):
        self._nx = nx
        self.dots = 0

    def dot(self, *args, **kwargs):
        self.dots += 1
        return self._nx.dot(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(self._nx, name)


def pot_with_counts(xs, xt, params, monkeypatch):
    """POT's solver, and the Dykstra iterations of each outer step."""
    original = ot.lowrank._LR_Dysktra
    counts = []

    def counted(eps1, eps2, eps3, p1, p2, alpha, stopThr, numItermax, warn, nx=None):
        proxy = _CountingBackend(nx)
        out = original(eps1, eps2, eps3, p1, p2, alpha, stopThr, numItermax, warn, proxy)
        counts.append(proxy.dots // 6)
        return out

    monkeypatch.setattr(ot.lowrank, "_LR_Dysktra", counted)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        Q, R, g, log = ot.lowrank.lowrank_sinkhorn(xs, xt, log=True, **params)
    return Q, R, g, log, np.array(counts)


def rel_row_diff(y, ref):
    return float(np.mean(np.linalg.norm(y - ref, axis=1) / np.linalg.norm(ref, axis=1)))


@pytest.fixture(scope="module")
def data():
    return clouds()


@pytest.mark.parametrize("setting", sorted(SETTINGS))
def test_images_within_5_percent_of_pot(setting, data, monkeypatch):
    xs, xt = data
    params = dict(PAPER, **SETTINGS[setting])
    Q0, R0, g0, pot_log, pot_iters = pot_with_counts(xs, xt, params, monkeypatch)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        Q, R, g, log = lowrank_sinkhorn(xs, xt, log=True, **params)
    y_pot = lowrank_barycentric(Q0, R0, g0, xt)
    y = lowrank_barycentric(Q, R, g, xt)
    diff = rel_row_diff(y, y_pot)
    native_iters = log["inner_iterations"]
    print(
        f"{setting}: image diff {diff:.2e}; Dykstra iterations POT {pot_iters.sum()} native "
        f"{native_iters.sum()}; steps at numItermax POT {(pot_iters >= params['numItermax']).sum()} "
        f"native {(native_iters >= params['numItermax']).sum()}"
    )
    assert diff < 0.05
    # The images are not trivially equal: they differ from the target mean by more than 5 %.
    spread = rel_row_diff(np.broadcast_to(xt.mean(0), y_pot.shape), y_pot)
    assert spread > diff
    assert len(pot_iters) == len(native_iters) == 100
    # Comparable work: total Dykstra iterations within 10 % of POT's.
    assert abs(int(native_iters.sum()) - int(pot_iters.sum())) <= 0.1 * pot_iters.sum()
    assert Q.shape == Q0.shape and R.shape == R0.shape and g.shape == g0.shape
    # The objective POT reports agrees too.
    assert log["value_linear"] == pytest.approx(float(pot_log["value_linear"]), rel=1e-3)
    assert log["value"] == pytest.approx(float(pot_log["value"]), rel=1e-3, abs=1e-6)


@pytest.mark.parametrize("setting", sorted(SETTINGS))
def test_marginal_constraints(setting, data):
    xs, xt = data
    params = dict(PAPER, **SETTINGS[setting])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        Q, R, g, log = lowrank_sinkhorn(xs, xt, log=True, **params)
    n, m = len(xs), len(xt)
    row_err = np.abs(Q.sum(1) - 1 / n).sum() + np.abs(R.sum(1) - 1 / m).sum()
    if log["converged"]:
        assert row_err <= params["stopThr"] * (1 + 1e-6) + Q.size * 1e-16 + R.size * 1e-16
    assert row_err < 1e-5
    assert np.abs(Q.sum(0) - g).sum() < 1e-5
    assert np.abs(R.sum(0) - g).sum() < 1e-5
    assert np.all(g >= params["alpha"]) and np.all(Q > 0) and np.all(R > 0)
    P1 = Q @ ((R.T @ np.ones(m)) / g)
    assert abs(np.abs(P1 - 1 / n).sum() + np.abs(R @ ((Q.T @ np.ones(n)) / g) - 1 / m).sum()) == pytest.approx(
        log["marginal_error"], rel=1e-6, abs=1e-15
    )


def test_thread_count_does_not_change_the_result(data):
    xs, xt = data
    one = lowrank_sinkhorn(xs, xt, reg=1e-3, rank=10, numItermax=500, threads=1)
    two = lowrank_sinkhorn(xs, xt, reg=1e-3, rank=10, numItermax=500, threads=2)
    for x, y in zip(one, two):
        np.testing.assert_array_equal(x, y)


def test_other_inits_and_log(data):
    xs, xt = data
    for init in ("deterministic", "native-random", "kmeans"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            Q, R, g, log = lowrank_sinkhorn(xs, xt, reg=1e-2, rank=6, init=init, log=True)
        assert Q.shape == (len(xs), 6) and R.shape == (len(xt), 6) and g.shape == (6,)
        assert log["rank"] == 6 and log["marginal_error"] < 1e-5
        assert set(log) >= {"value", "value_linear", "inner_iterations", "converged", "marginal_error"}
    # kmeans: same start as POT's (sklearn + POT's sinkhorn), so the images agree with POT's.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        p = dict(reg=1e-2, rank=6, init="kmeans")
        ref = lowrank_barycentric(*ot.lowrank.lowrank_sinkhorn(xs, xt, **p), xt)
    assert rel_row_diff(lowrank_barycentric(*lowrank_sinkhorn(xs, xt, **p), xt), ref) < 0.05


def test_warns_like_pot_when_dykstra_hits_numitermax(data):
    xs, xt = data
    with pytest.warns(UserWarning, match="Dykstra did not converge"):
        _, _, _, log = lowrank_sinkhorn(xs, xt, reg=1e-4, numItermax=3, log=True)
    assert not log["converged"] and log["inner_iterations"].max() == 3


def test_barycentric_images_without_the_dense_plan(data):
    xs, xt = data
    Q, R, g = lowrank_sinkhorn(xs, xt, reg=1e-2, rank=7)
    P = Q @ np.diag(1 / g) @ R.T
    np.testing.assert_allclose(lowrank_barycentric(Q, R, g, xt), (P @ xt) / P.sum(1)[:, None], rtol=1e-10)


@pytest.mark.parametrize("setting", sorted(SETTINGS))
def test_float32_products_images_within_5_percent_of_pot(setting, data):
    """``products="float32"``: images still within 5 % of POT's float64 solver."""
    xs, xt = data
    params = dict(PAPER, **SETTINGS[setting])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        y_pot = lowrank_barycentric(*ot.lowrank.lowrank_sinkhorn(xs, xt, **params), xt)
        Q, R, g, log = lowrank_sinkhorn(xs, xt, log=True, products="float32", **params)
        y64 = lowrank_barycentric(*lowrank_sinkhorn(xs, xt, **params), xt)
    y = lowrank_barycentric(Q, R, g, xt)
    diff = rel_row_diff(y, y_pot)
    print(f"{setting}: float32 products, image diff vs POT {diff:.2e} (float64: {rel_row_diff(y64, y_pot):.2e})")
    assert diff < 0.05
    assert not np.array_equal(y, y64)  # the option really changes the arithmetic
    assert log["marginal_error"] < 1e-5 and Q.dtype == np.float64


def test_float32_products_thread_count_does_not_change_the_result(data):
    xs, xt = data
    one = lowrank_sinkhorn(xs, xt, reg=1e-3, rank=10, numItermax=500, threads=1, products="float32")
    two = lowrank_sinkhorn(xs, xt, reg=1e-3, rank=10, numItermax=500, threads=3, products="float32")
    for x, y in zip(one, two):
        np.testing.assert_array_equal(x, y)
    with pytest.raises(ValueError):
        lowrank_sinkhorn(xs, xt, products="float16")


def test_bad_input():
    xs, xt = clouds(12, 10, 3)
    with pytest.raises(steermap.SteermapError) as e:
        lowrank_sinkhorn(xs, xt[:, :2])
    assert e.value.code == "invalid_argument"
    bad = xs.copy()
    bad[2, 1] = np.nan
    for kwargs in (
        dict(X_s=bad, X_t=xt),
        dict(X_s=xs, X_t=xt, rank=0),
        dict(X_s=xs, X_t=xt, alpha=0.5),
        dict(X_s=xs, X_t=xt, reg=-1.0),
        dict(X_s=xs, X_t=xt, numItermax=0),
        dict(X_s=xs, X_t=xt, a=np.full(12, 0.5)),
        dict(X_s=xs, X_t=xt, a=np.full(11, 1 / 11)),
        dict(X_s=xs[:0], X_t=xt),
    ):
        with pytest.raises(steermap.SteermapError) as e:
            lowrank_sinkhorn(**kwargs)
        assert e.value.code == "invalid_argument", kwargs
    with pytest.raises(ValueError):
        lowrank_sinkhorn(xs[0], xt)
    with pytest.raises(ValueError):
        lowrank_sinkhorn(xs, xt, init="nope")
    with pytest.raises(ValueError):
        lowrank_sinkhorn(xs, xt, gamma_init="nope")
    with pytest.raises((TypeError, ValueError)):
        lowrank_sinkhorn([["a", "b", "c"]], xt)
    with pytest.raises(TypeError):
        steermap._native.ot_lowrank_sinkhorn(xs.astype(np.float32), xt, reg=0.1)
    with pytest.raises(steermap.SteermapError):
        lowrank_barycentric(np.ones((3, 2)), np.ones((4, 2)), np.array([0.5, 0.0]), np.ones((4, 3)))
