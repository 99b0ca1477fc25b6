"""Fitting: gate, tails, transport solvers, directions, baselines (synthetic data, known structure)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from helpers.export import rust_cross_check, small_data, train_tails
from steermap_export.fit import fit_artifact, write_artifact
from steermap_export.fit.gate import fit_gate
from steermap_export.fit.splits import make_split
from steermap_export.fit.tails import compute_tails
from steermap_export.reference import Steerer, read_file, validate_deep

LOWRANK_FAST = {"numItermax": 30}  # fewer Dykstra iterations than the paper's 5000: same code path, faster


@pytest.fixture(scope="module")
def data():
    return small_data()


# ------------------------------------------------------------------ gate
def test_gate_matches_sklearn_predict_proba(data):
    rows, phi, ql, qh, low, high = train_tails(data)
    X = np.asarray(data.hidden[0], np.float64)[rows]
    rng = np.random.default_rng(1)
    src, tgt = rng.permutation(high), rng.permutation(low)
    ntr_s, ntr_t = int(0.7 * len(src)), int(0.7 * len(tgt))
    gate = fit_gate(X[src[:ntr_s]], X[tgt[:ntr_t]], oof_accuracy=True, backend="sklearn")
    held = np.concatenate([X[src[ntr_s:]], X[tgt[ntr_t:]]])
    p_sk = gate.model.predict_proba(held)[:, 1]  # class 1 = source
    # float64 parameters reproduce scikit-learn to rounding
    assert np.max(np.abs(gate.proba(held) - p_sk)) < 1e-12
    # ... and as stored in the artifact (f32), through the reference runtime's gate
    w32, b32 = gate.weight.astype(np.float32).astype(np.float64), float(np.float32(gate.bias))
    A32, B32 = float(np.float32(gate.A)), float(np.float32(gate.B))
    p32 = 1 / (1 + np.exp(A32 * (held @ w32 + b32) + B32))
    assert np.max(np.abs(p32 - p_sk)) < 1e-5
    margin = np.abs(p_sk - 0.5) > 1e-4
    assert np.array_equal(((A32 * (held @ w32 + b32) + B32) < 0)[margin], (p_sk > 0.5)[margin])
    assert 0.8 < gate.oof_accuracy <= 1.0 and 0.8 < gate.train_accuracy <= 1.0


def test_gate_is_the_papers_svm_and_platt_sigmoid(data):
    """The paper's hyperparameters, pinned independently of the model the gate wraps: the weights are a
    freshly fitted ``SVC(kernel="linear", C=0.1)``'s (libsvm, deterministic), and (A, B) are Platt's
    sigmoid fitted here (scipy, Platt's smoothed targets) to out-of-fold decision values of the same
    SVM over 5 stratified folds (shuffled, seed 0)."""
    from scipy.optimize import minimize
    from sklearn.model_selection import StratifiedKFold, cross_val_predict
    from sklearn.svm import SVC

    rows, phi, ql, qh, low, high = train_tails(data)
    X = np.asarray(data.hidden[0], np.float64)[rows]
    Xs, Xt = X[high], X[low]
    gate = fit_gate(Xs, Xt, oof_accuracy=False)
    XX = np.concatenate([Xs, Xt])
    y = np.r_[np.ones(len(Xs)), np.zeros(len(Xt))]
    svm = SVC(kernel="linear", C=0.1).fit(XX, y)
    np.testing.assert_allclose(gate.weight, svm.coef_[0], rtol=1e-9, atol=1e-12)
    assert gate.bias == pytest.approx(svm.intercept_[0], rel=1e-9, abs=1e-12)
    folds = StratifiedKFold(n_splits=5, shuffle=True, random_state=0)
    s = cross_val_predict(SVC(kernel="linear", C=0.1), XX, y, cv=folds, method="decision_function")
    n1, n0 = y.sum(), len(y) - y.sum()
    t = np.where(y == 1, (n1 + 1) / (n1 + 2), 1 / (n0 + 2))

    def nll(ab):
        z = ab[0] * s + ab[1]  # p = 1 / (1 + exp(z))
        return float(np.sum(t * np.logaddexp(0, z) + (1 - t) * np.logaddexp(0, -z)))

    A, B = minimize(
        nll,
        [0.0, np.log((n0 + 1) / (n1 + 1))],
        method="Nelder-Mead",
        options={"xatol": 1e-10, "fatol": 1e-12, "maxiter": 4000},
    ).x
    assert pytest.approx(A, rel=1e-3, abs=1e-4) == gate.A and pytest.approx(B, rel=1e-3, abs=1e-4) == gate.B
    assert gate.A < 0  # the source side (larger decision values) gets the larger probability


def test_artifact_gate_fires_on_source_both_directions(data):
    rows, phi, ql, qh, low, high = train_tails(data)
    for direction in ("decrease", "increase"):
        art = fit_artifact(data, direction=direction, method="mean-difference", gate_oof_accuracy=False)
        st = Steerer(art)
        X = np.asarray(data.hidden[1], np.float32)[rows]
        src = high if direction == "decrease" else low
        tgt = low if direction == "decrease" else high
        fired_src = np.mean([bool(st.apply(1, X[i][None], 1, 0.0)[1]) for i in src])
        fired_tgt = np.mean([bool(st.apply(1, X[i][None], 1, 0.0)[1]) for i in tgt])
        assert fired_src > 0.85 and fired_tgt < 0.15, (direction, fired_src, fired_tgt)


# ------------------------------------------------------------------ tails and splits
def test_tails_sizes_and_rules():
    phi = np.arange(21, dtype=float)  # quantiles fall on samples: q_0.25 = 5, q_0.75 = 15
    t = compute_tails(phi, 0.25)
    assert (t.q_low, t.q_high) == (5.0, 15.0)
    assert len(t.low) == 5 and len(t.high) == 5  # strict <, as the authors' code
    t2 = compute_tails(phi, 0.25, low_rule="le")
    assert len(t2.low) == 6 and len(t2.high) == 5  # <= as the paper's equation
    t3 = compute_tails(np.random.default_rng(0).random(1000), 0.1)
    assert abs(len(t3.low) - 100) <= 1 and abs(len(t3.high) - 100) <= 1


def test_fit_tails_use_training_rows_only(data):
    sp = make_split(data, "tasks-suite", suite=0, train_tasks=1)
    art = fit_artifact(data, split=sp, method="mean-difference", gate_oof_accuracy=False, min_tail_samples=5)
    from steermap_export.data.features import speed

    phi = speed(data.action)[sp.train]
    f = art.manifest["feature"]
    assert f["q_low"] == pytest.approx(np.quantile(phi, 0.25)) and f["q_high"] == pytest.approx(np.quantile(phi, 0.75))
    s = art.manifest["provenance"]["samples"]
    assert s["train_tail_low"] == int(np.sum(phi < f["q_low"])) and s["train_tail_high"] == int(
        np.sum(phi > f["q_high"])
    )
    assert art.manifest["provenance"]["gate_accuracy_kind"] == "held-out split rows"


def test_generalisation_splits(data):
    ok = data.episode_successful()
    s1 = make_split(data, "1", task=0)
    assert set(np.unique(data.task_index[s1.train | s1.test])) == {0}
    assert not set(data.episode_index[s1.train]) & set(data.episode_index[s1.test])
    s2 = make_split(data, "episodes-suite")
    assert set(np.unique(data.task_index[s2.train])) == set(np.unique(data.task_index[s2.test]))
    assert not set(data.episode_index[s2.train]) & set(data.episode_index[s2.test])
    s3 = make_split(data, "tasks-suite", suite="suite-1", train_tasks=[2])
    assert set(np.unique(data.task_index[s3.train])) == {2} and set(np.unique(data.task_index[s3.test])) == {3}
    s4 = make_split(data, "cross-suite", train_suite="suite-0", test_suite=1)
    assert set(np.unique(data.suite_index[s4.train])) == {0} and set(np.unique(data.suite_index[s4.test])) == {1}
    for s in (s1, s2, s3, s4):
        assert np.all(ok[s.train]) and np.all(ok[s.test])  # successful episodes only
    assert make_split(data, "all", success_only=False).train.all()


# ------------------------------------------------------------------ transport
def test_emd_equal_sizes_images_are_the_assigned_targets(data, tmp_path, steermap_bin):
    from scipy.optimize import linear_sum_assignment

    rows, phi, ql, qh, low, high = train_tails(data)
    k = min(len(low), len(high))
    art = fit_artifact(data, solver="emd", store_plan=True, max_tail_samples=k, steps="0", gate_oof_accuracy=False)
    back = write_artifact(tmp_path / "emd.steer.safetensors", art)
    validate_deep(back)
    src, img, tgt = back.f64("steps.0.source"), back.f64("steps.0.image"), back.f64("steps.0.target")
    assert len(src) == len(tgt) == k
    C = ((src[:, None, :] - tgt[None, :, :]) ** 2).sum(-1)
    r, c = linear_sum_assignment(C)
    np.testing.assert_array_equal(img[r], tgt[c])  # a permutation: every image IS its assigned target
    assert back.manifest["map"]["plan"] == "sparse" and len(back.tensors["steps.0.plan.rows"]) == k
    rust_cross_check(steermap_bin, art, tmp_path, data.hidden)


def _lowrank_reference(Xs, Xt, params):
    import ot

    Q, R, g, _ = ot.lowrank.lowrank_sinkhorn(X_s=Xs, X_t=Xt, reg=1e-4, log=True, **params)
    return Q, R, g, (Q / g) @ R.T


@pytest.mark.parametrize("direction", ["decrease", "increase"])
def test_pot_lowrank_reproduces_pot_and_paper_orientation(data, direction, tmp_path, steermap_bin):
    rows, phi, ql, qh, low, high = train_tails(data)
    art = fit_artifact(
        data,
        solver="pot-lowrank",
        solver_params=LOWRANK_FAST,
        store_plan=True,
        steps="all",
        direction=direction,
        gate_oof_accuracy=False,
    )
    validate_deep(art)
    X = np.asarray(data.hidden[1], np.float64)[rows]
    Xs, Xt = X[high], X[low]  # the authors: Xs = high states, Xt = low states
    Q, R, g, P = _lowrank_reference(Xs, Xt, LOWRANK_FAST)
    if direction == "decrease":  # H2L: coupling rows, normalised
        expect = (P @ Xt) / P.sum(1)[:, None]
        np.testing.assert_allclose(art.f64("steps.1.source"), Xs, rtol=0, atol=1e-6)
        np.testing.assert_allclose(art.f64("steps.1.plan.q"), Q, rtol=1e-6, atol=1e-12)
    else:  # L2H: the authors' column normalisation coupling[:, j] / sum @ Xs
        coupling = len(Xs) * P
        expect = np.stack([(coupling[:, j] / coupling[:, j].sum()) @ Xs for j in range(len(Xt))])
        np.testing.assert_allclose(art.f64("steps.1.source"), Xt, rtol=0, atol=1e-6)
        np.testing.assert_allclose(art.f64("steps.1.plan.q"), R, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(art.f64("steps.1.image"), expect, rtol=1e-5, atol=1e-5)
    prov = art.manifest["provenance"]["solver"]
    assert prov["name"] == "pot-lowrank" and prov["params"]["reg"] == 1e-4 and len(prov["iterations"]) == 2
    rust_cross_check(steermap_bin, art, tmp_path, data.hidden)


def test_sinkhorn_dense_plan_and_apply(data, tmp_path, steermap_bin):
    art = fit_artifact(
        data,
        solver="sinkhorn",
        store_plan=True,
        direction="increase",
        steps="1",
        gate_oof_accuracy=False,
        storage_dtype="f16",
    )
    validate_deep(art)
    assert art.manifest["map"]["plan"] == "dense" and art.manifest["requires"] == ["half-precision"]
    assert art.manifest["provenance"]["disabled_steps"] == [0]
    st = Steerer(art)
    rows, phi, ql, qh, low, high = train_tails(data)
    h = np.asarray(data.hidden[0], np.float32)[rows][low[0]]
    out, steered = st.apply(0, h[None], 1, 1.0)  # disabled step: never fires
    assert steered == [] and np.array_equal(out[0], h)
    h1 = art.f32("steps.1.source")[0]
    out, steered = st.apply(1, h1[None], 1, 1.0)
    assert steered == [0], "the gate must fire on a stored source row (its own training tail)"
    np.testing.assert_array_equal(out[0], art.f32("steps.1.image")[0])
    rust_cross_check(steermap_bin, art, tmp_path, data.hidden)


def test_dimas_apply_alpha_interpolates(data):
    art = fit_artifact(data, solver="emd", direction="decrease", steps="0", gate_oof_accuracy=False)
    st = Steerer(art)
    src, img = art.f32("steps.0.source"), art.f32("steps.0.image")
    for i in range(len(src)):
        out, steered = st.apply(0, src[i][None], 1, 0.5)
        if steered:
            np.testing.assert_allclose(out[0], 0.5 * src[i] + 0.5 * img[i], rtol=1e-6, atol=1e-6)
            break
    else:
        pytest.fail("gate never fired on a source sample")
    assert art.manifest["alpha"] == 0.5


# ------------------------------------------------------------------ baselines
def test_mean_difference_matches_formula(data, tmp_path, steermap_bin):
    rows, phi, ql, qh, low, high = train_tails(data)
    for direction, src, tgt in (("decrease", high, low), ("increase", low, high)):
        art = fit_artifact(data, method="mean-difference", direction=direction, gate_oof_accuracy=False)
        assert art.manifest["alpha"] == 1.0
        for m in range(2):
            X = np.asarray(data.hidden[m], np.float64)[rows]
            np.testing.assert_allclose(
                art.f64(f"steps.{m}.shift"), X[tgt].mean(0) - X[src].mean(0), rtol=1e-5, atol=1e-6
            )
        rust_cross_check(steermap_bin, art, tmp_path / direction, data.hidden)


@pytest.mark.parametrize("standardize", [False, True])
def test_regression_matches_formula(data, standardize, tmp_path, steermap_bin):
    from sklearn.linear_model import Ridge
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    rows, phi, ql, qh, low, high = train_tails(data)
    X = np.asarray(data.hidden[0], np.float64)[rows]
    art = fit_artifact(
        data, method="regression", direction="decrease", ridge_standardize=standardize, gate_oof_accuracy=False
    )
    w, b, s_star = (
        art.f64("steps.0.regression.weight"),
        art.f64("steps.0.regression.bias")[0],
        art.f64("steps.0.regression.target")[0],
    )
    ref = make_pipeline(StandardScaler(), Ridge(alpha=1.0)) if standardize else Ridge(alpha=1.0)
    ref.fit(X, phi)
    np.testing.assert_allclose(X @ w + b, ref.predict(X), rtol=1e-4, atol=1e-5)  # scaler folded into (w, b)
    assert s_star == pytest.approx(ql, rel=1e-6)  # decrease -> s* = q_low
    st = Steerer(art)
    for i in high:
        h = X[i].astype(np.float32)
        out, steered = st.apply(0, h[None], 1, 1.0)
        if steered:
            hd = h.astype(np.float64)
            expect = hd + (s_star - (w @ hd + b)) * w / (w @ w)
            np.testing.assert_allclose(out[0], expect, rtol=1e-5, atol=1e-5)
            assert abs(w @ out[0].astype(np.float64) + b - s_star) < 1e-3
            break
    else:
        pytest.fail("gate never fired")
    rust_cross_check(steermap_bin, art, tmp_path, data.hidden)


def test_write_read_roundtrip_and_determinism(data, tmp_path):
    a1 = fit_artifact(data, solver="emd", store_plan=True, created_at="2025-01-01T00:00:00Z", gate_oof_accuracy=False)
    a2 = fit_artifact(data, solver="emd", store_plan=True, created_at="2025-01-01T00:00:00Z", gate_oof_accuracy=False)
    from steermap_export.reference import encode

    assert encode(a1) == encode(a2)
    back = write_artifact(tmp_path / "x.steer.safetensors", a1)
    assert back == read_file(tmp_path / "x.steer.safetensors")
    assert back.manifest["provenance"]["created_at"] == "2025-01-01T00:00:00Z"


def test_custom_feature_callable(data):
    def gripper_weighted(action):
        return np.abs(action[:, 0]) + np.abs(action[:, 1])

    art = fit_artifact(
        data,
        feature=gripper_weighted,
        feature_definition="|dx|+|dy|",
        method="mean-difference",
        gate_oof_accuracy=False,
        min_tail_samples=5,
    )
    assert art.manifest["feature"]["name"] == "gripper-weighted"
    assert art.manifest["feature"]["definition"] == "|dx|+|dy|"


def _worker_waiting_for(parent: int, ready) -> None:
    from steermap_export.fit.fitter import end_with_parent

    end_with_parent(parent, poll_s=0.1)
    ready.set()
    time.sleep(60)  # a long step: only the watcher can end it early


def test_step_workers_end_when_the_fitting_process_dies():
    import multiprocessing
    import subprocess
    import sys

    fitting = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    ctx = multiprocessing.get_context("fork")
    ready = ctx.Event()
    worker = ctx.Process(target=_worker_waiting_for, args=(fitting.pid, ready))
    worker.start()
    try:
        assert ready.wait(10)
        time.sleep(0.3)
        assert worker.is_alive()  # the parent lives: the worker goes on
        fitting.kill()
        fitting.wait()
        worker.join(10)
        assert not worker.is_alive() and worker.exitcode == 1
    finally:
        fitting.kill()
        worker.kill()
