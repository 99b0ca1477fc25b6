"""fit/transport.py: the native solvers (steermap.ot) against their POT twins, names, provenance."""

from __future__ import annotations

import numpy as np
import pytest

from steermap_export.errors import ExportError
from steermap_export.fit.transport import DEFAULT_PARAMS, PLAN_KINDS, SOLVERS, check_solver, solve

pytest.importorskip("ot")


def tails(n, k, d=12, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, d)), rng.normal(size=(k, d)) + 0.5


def plan_cost(res, Xr, Xc):
    P = res.plan.to_dense()
    M = ((Xr[:, None, :] - Xc[None, :, :]) ** 2).sum(-1)
    return float((P * M).sum())


def test_every_solver_has_a_plan_kind_and_defaults():
    assert set(SOLVERS) == set(PLAN_KINDS) == {"emd", "pot-emd", "sinkhorn", "pot-sinkhorn", "lowrank", "pot-lowrank"}
    for name in SOLVERS:
        assert check_solver(name) == DEFAULT_PARAMS[name]
    with pytest.raises(ExportError) as e:
        check_solver("emd", {"numThreads": 2})  # POT's parameter, not the native solver's
    assert e.value.code == "unknown_solver"
    with pytest.raises(ExportError) as e:
        check_solver("emd", {"algorithm": "auction"})
    assert e.value.code == "invalid_argument"


@pytest.mark.parametrize(("n", "k"), [(80, 80), (70, 110)])
def test_native_emd_cost_equals_pot_emd(n, k):
    Xr, Xc = tails(n, k, seed=n + k)
    nat, ref = solve("emd", Xr, Xc), solve("pot-emd", Xr, Xc)
    assert nat.plan.kind == ref.plan.kind == "sparse"
    c_nat, c_ref = plan_cost(nat, Xr, Xc), plan_cost(ref, Xr, Xc)
    assert abs(c_nat - c_ref) <= 1e-9 * c_ref
    assert abs(nat.info["cost"] - ref.info["cost"]) <= 1e-9 * ref.info["cost"]
    assert nat.info["converged"] and nat.info["marginal_error"] < 1e-12
    # Continuous random data: the optimum is unique, so the images agree too.
    np.testing.assert_allclose(nat.plan.barycentric(Xc), ref.plan.barycentric(Xc), atol=1e-9)
    for key in ("solver", "params", "iterations", "converged", "marginal_error"):
        assert key in nat.info
    assert nat.info["solver"] == "emd" and nat.info["algorithm"] == ("assignment" if n == k else "network_simplex")


def test_native_sinkhorn_plan_matches_pot_sinkhorn():
    Xr, Xc = tails(90, 60, seed=3)
    params = {"eps_rel": 0.05, "stopThr": 1e-13, "numItermax": 100_000}
    nat, ref = solve("sinkhorn", Xr, Xc, params), solve("pot-sinkhorn", Xr, Xc, {**params, "stopThr": 1e-15})
    assert nat.info["reg"] == pytest.approx(ref.info["reg"], rel=1e-12)
    assert nat.info["converged"] and nat.info["marginal_error"] < 1e-12
    assert np.max(np.abs(nat.plan.dense - ref.plan.dense)) < 1e-6 * ref.plan.dense.max()


def test_native_errors_are_export_errors():
    Xr, Xc = tails(5, 5)
    with pytest.raises(ExportError) as e:
        solve("emd", Xr, np.full_like(Xc, np.nan))
    assert e.value.code == "invalid_argument"
    with pytest.raises(ExportError) as e:
        solve("sinkhorn", np.zeros((3, 2)), np.zeros((3, 2)))  # all costs zero: reg = 0
    assert e.value.code == "solver_failed"


def test_lowrank_is_wired_to_the_native_solver():
    import steermap.ot

    Xr, Xc = tails(40, 30, seed=4)
    if not hasattr(steermap.ot, "lowrank_sinkhorn"):
        with pytest.raises(ExportError) as e:
            solve("lowrank", Xr, Xc)
        assert e.value.code == "solver_failed" and "pot-lowrank" in str(e.value)
        return
    res = solve("lowrank", Xr, Xc, {"numItermax": 30})
    assert res.plan.kind == "low-rank" and res.info["solver"] == "lowrank"
    assert res.plan.q.shape == (40, 30) and res.plan.r.shape == (30, 30)


def test_lowrank_products_default_to_float32_and_stay_close_to_float64():
    import steermap.ot

    if not hasattr(steermap.ot, "lowrank_sinkhorn"):
        pytest.skip("this steermap build has no native lowrank_sinkhorn")
    Xr, Xc = tails(60, 50, seed=7)
    f32 = solve("lowrank", Xr, Xc, {"numItermax": 200})
    f64 = solve("lowrank", Xr, Xc, {"numItermax": 200, "products": "float64"})
    assert f32.info["params"]["products"] == "float32" and f64.info["params"]["products"] == "float64"
    a, b = f32.plan.barycentric(Xc), f64.plan.barycentric(Xc)
    diff = np.mean(np.linalg.norm(a - b, axis=1) / np.linalg.norm(b, axis=1))
    assert 0 < diff < 0.05  # the products really changed precision, and the images did not move
    with pytest.raises(ExportError) as e:
        solve("lowrank", Xr, Xc, {"products": "float16"})
    assert e.value.code == "invalid_argument" and "products" in str(e.value)
