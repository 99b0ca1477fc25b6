"""steermap.ot against POT (n <= 400): exact cost to 1e-9 relative, Sinkhorn plan to 1e-6."""

from __future__ import annotations

import numpy as np
import pytest
import steermap
from steermap import ot as sot

pot = pytest.importorskip("ot")


def clouds(n, m, d, seed):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, d)), rng.normal(size=(m, d)) + 0.3


def weights(k, seed):
    w = np.random.default_rng(seed).uniform(0.1, 1.0, size=k)
    return w / w.sum()


def test_cost_matches_pot_dist():
    xs, xt = clouds(120, 90, 17, 0)
    np.testing.assert_allclose(sot.sqeuclidean_cost(xs, xt), pot.dist(xs, xt), rtol=1e-10, atol=1e-10)
    assert sot.sqeuclidean_cost(xs, xt, threads=1).tobytes() == sot.sqeuclidean_cost(xs, xt, threads=2).tobytes()


@pytest.mark.parametrize(
    ("n", "m", "given"),
    [(400, 400, False), (300, 300, True), (257, 400, False), (400, 123, True), (1, 5, False)],
)
def test_emd_cost_equals_pot(n, m, given):
    xs, xt = clouds(n, m, 24, n + m)
    a, b = (weights(n, 1), weights(m, 2)) if given else (None, None)
    res = sot.emd(xs, xt, a, b)
    M = pot.dist(xs, xt)
    ref = pot.emd2(np.full(n, 1 / n) if a is None else a, np.full(m, 1 / m) if b is None else b, M, numItermax=10**8)
    assert abs(res.cost - ref) <= 1e-9 * abs(ref), (res.cost, ref)
    assert res.info["converged"]
    assert res.info["max_dual_violation"] <= 1e-9 * M.max()
    # Feasible plan with the right marginals.
    P = np.zeros((n, m))
    np.add.at(P, (res.rows, res.cols), res.values)
    np.testing.assert_allclose(P.sum(1), np.full(n, 1 / n) if a is None else a, atol=1e-12)
    np.testing.assert_allclose(P.sum(0), np.full(m, 1 / m) if b is None else b, atol=1e-12)
    assert res.info["algorithm"] == ("assignment" if (n == m and not given) else "network_simplex")


def test_emd_both_algorithms_agree_with_ties():
    # Integer grid points: many equal costs, many optimal plans.
    rng = np.random.default_rng(5)
    xs = rng.integers(0, 3, size=(60, 2)).astype(float)
    xt = rng.integers(0, 3, size=(60, 2)).astype(float)
    ref = pot.emd2(np.full(60, 1 / 60), np.full(60, 1 / 60), pot.dist(xs, xt))
    for alg in ("assignment", "network_simplex"):
        assert abs(sot.emd(xs, xt, algorithm=alg).cost - ref) <= 1e-9 * max(ref, 1e-300) + 1e-15


@pytest.mark.parametrize(("n", "m", "given"), [(200, 200, False), (150, 220, True)])
def test_sinkhorn_plan_matches_pot_log(n, m, given):
    xs, xt = clouds(n, m, 16, 7)
    a, b = (weights(n, 3), weights(m, 4)) if given else (np.full(n, 1 / n), np.full(m, 1 / m))
    M = pot.dist(xs, xt)
    reg = 0.05 * float(np.median(M))
    ref = pot.sinkhorn(a, b, M, reg, method="sinkhorn_log", numItermax=100_000, stopThr=1e-14)
    res = sot.sinkhorn(xs, xt, reg, a, b, stop_thr=1e-13, max_iter=100_000)
    assert res.info["converged"]
    assert res.info["marginal_error"] < 1e-12
    assert np.max(np.abs(res.plan - ref)) < 1e-6
    # Far tighter in fact, relative to the plan's scale.
    assert np.max(np.abs(res.plan - ref)) < 1e-6 * ref.max()
    flat = sot.sinkhorn(xs, xt, reg, a, b, stop_thr=1e-13, max_iter=100_000, eps_scaling=0, threads=1)
    assert np.max(np.abs(flat.plan - res.plan)) < 1e-6 * ref.max()


def test_sinkhorn_thread_count_does_not_change_plan():
    xs, xt = clouds(300, 270, 8, 9)
    r1 = sot.sinkhorn(xs, xt, 1.0, threads=1)
    r2 = sot.sinkhorn(xs, xt, 1.0, threads=2)
    assert r1.plan.tobytes() == r2.plan.tobytes()
    assert r1.info["iterations"] == r2.info["iterations"]


def test_barycentric_images():
    xs, xt = clouds(50, 40, 5, 11)
    res = sot.emd(xs, xt)
    P = np.zeros(res.shape)
    np.add.at(P, (res.rows, res.cols), res.values)
    want = P @ xt / P.sum(1, keepdims=True)
    np.testing.assert_allclose(sot.barycentric_images(res, xt), want, rtol=1e-12, atol=1e-12)
    sk = sot.sinkhorn(xs, xt, 2.0)
    want = sk.plan @ xt / sk.plan.sum(1, keepdims=True)
    np.testing.assert_allclose(sot.barycentric_images(sk, xt), want, rtol=1e-10, atol=1e-12)
    with pytest.raises(steermap.SteermapError) as e:
        sot.barycentric_images(np.zeros((3, 40)), xt)
    assert e.value.code == "solver_failed"


@pytest.mark.parametrize(
    "call",
    [
        lambda: sot.emd(np.zeros((3, 2)), np.zeros((3, 4))),
        lambda: sot.emd(np.zeros((0, 2)), np.zeros((3, 2))),
        lambda: sot.emd(np.array([[np.nan, 0.0]]), np.zeros((3, 2))),
        lambda: sot.emd(np.zeros((2, 2)), np.zeros((2, 2)), a=[0.5, 0.6]),
        lambda: sot.emd(np.zeros((2, 2)), np.zeros((2, 2)), a=[-1.0, 2.0], b=[0.5, 0.5]),
        lambda: sot.emd(np.zeros((2, 2)), np.zeros((2, 2)), a=[1.0]),
        lambda: sot.emd_with_cost(np.ones((2, 3)), algorithm="assignment"),
        lambda: sot.sinkhorn(np.zeros((2, 2)), np.zeros((2, 2)), reg=0.0),
        lambda: sot.sinkhorn(np.zeros((2, 2)), np.zeros((2, 2)), reg=float("nan")),
    ],
)
def test_bad_input_is_a_typed_error(call):
    with pytest.raises(steermap.SteermapError) as e:
        call()
    assert e.value.code == "invalid_argument"


def test_wrong_argument_types():
    with pytest.raises(ValueError):
        sot.emd(np.zeros(3), np.zeros((3, 1)))
    with pytest.raises(ValueError):
        sot.emd_with_cost(np.ones((2, 2)), algorithm="auction")
    with pytest.raises((TypeError, ValueError)):
        sot.emd([["x"]], np.zeros((1, 1)))


@pytest.mark.parametrize(
    "values",
    [
        np.arange(7.0),  # odd count
        np.arange(8.0)[::-1],  # even count
        np.array([3.0]),
        np.array([2.0, 1.0]),
        np.random.default_rng(0).normal(size=1001),
        np.random.default_rng(1).normal(size=(300, 400)),  # even, above the selection threshold
        np.random.default_rng(2).normal(size=(301, 401)) * 1e3,  # odd
        np.floor(np.random.default_rng(3).uniform(0, 4, size=(500, 300))),  # ties at the middle
        np.full((250, 400), 7.25),
        np.sort(np.random.default_rng(4).uniform(size=200_001)),
    ],
)
def test_median_equals_numpy_exactly(values):
    want = np.median(values)
    for threads in (1, 2, 3):
        got = sot.median(values, threads=threads)
        assert got == want and type(got) is float


def test_median_of_a_cost_matrix_and_nan():
    xs, xt = clouds(350, 300, 20, 5)
    M = sot.sqeuclidean_cost(xs, xt)
    assert sot.median(M) == np.median(M)
    assert sot.median(M[:, :299]) == np.median(M[:, :299])  # a non-contiguous view
    M[100, 7] = np.nan
    assert np.isnan(sot.median(M))
    with pytest.raises(steermap.SteermapError) as e:
        sot.median(np.zeros(0))
    assert e.value.code == "invalid_argument"
