"""The gate on a precomputed Gram matrix (both backends: scikit-learn's libsvm and the native
one) is the linear-kernel SVM it replaces (issue 13): same weights, same Platt sigmoid, same
out-of-fold accuracy, on tails that overlap (many support vectors, the slow case)."""

from __future__ import annotations

import pickle
import warnings

import numpy as np
import pytest
from sklearn.calibration import CalibratedClassifierCV
from sklearn.model_selection import StratifiedKFold, cross_val_predict
from sklearn.svm import SVC

from steermap_export.fit.gate import fit_gate, gate_fires


def overlapping_tails(n=250, d=30, shift=2.0, seed=3):
    rng = np.random.default_rng(seed)
    u = rng.normal(size=d)
    u /= np.linalg.norm(u)
    return rng.normal(size=(n, d)) + shift * u, rng.normal(size=(n + 17, d)), rng.normal(size=(200, d)) + shift * u


@pytest.mark.parametrize("backend", ["sklearn", "native"])
@pytest.mark.parametrize("C,cv,seed", [(0.1, 5, 0), (1.0, 3, 7)])
def test_gram_gate_equals_the_linear_kernel_gate(C, cv, seed, backend):
    Xs, Xt, held = overlapping_tails()
    gate = fit_gate(Xs, Xt, C=C, cv=cv, seed=seed, oof_accuracy=True, backend=backend)
    X = np.concatenate([Xs, Xt])
    y = np.r_[np.ones(len(Xs), np.int64), np.zeros(len(Xt), np.int64)]
    folds = StratifiedKFold(n_splits=cv, shuffle=True, random_state=seed)
    ref = CalibratedClassifierCV(SVC(kernel="linear", C=C), method="sigmoid", ensemble=False, cv=folds)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", category=FutureWarning)
        ref.fit(X, y)
    svc, cal = ref.calibrated_classifiers_[0].estimator, ref.calibrated_classifiers_[0].calibrators[0]
    assert svc.support_.size > 100  # overlapping tails: a hard SVM problem, not a separable one
    np.testing.assert_allclose(gate.weight, svc.coef_[0], rtol=1e-8, atol=1e-10)
    assert gate.bias == pytest.approx(svc.intercept_[0], rel=1e-8, abs=1e-10)
    # native: Newton's optimum of scikit-learn's sigmoid objective, which L-BFGS-B approaches
    # to its gtol = 1e-6 (measured differences ~1e-9 in A, B and p)
    tol = 1e-8 if backend == "sklearn" else 1e-6
    assert pytest.approx(cal.a_, rel=tol) == gate.A
    assert pytest.approx(cal.b_, rel=tol, abs=tol) == gate.B
    p_ref = ref.predict_proba(held)[:, 1]
    assert np.max(np.abs(gate.proba(held) - p_ref)) < (1e-9 if backend == "sklearn" else 1e-7)
    if backend == "sklearn":
        assert np.max(np.abs(gate.model.predict_proba(held)[:, 1] - p_ref)) < 1e-9
    s_oof = cross_val_predict(SVC(kernel="linear", C=C), X, y, cv=folds, method="decision_function")
    oof = float(np.mean(gate_fires(gate.A * s_oof + gate.B) == (y == 1)))
    assert gate.oof_accuracy == pytest.approx(oof, abs=1.0 / len(y))  # a row at the threshold may flip


def test_the_gate_model_pickles():
    Xs, Xt, held = overlapping_tails(n=40, d=5)
    gate = fit_gate(Xs, Xt, oof_accuracy=False, backend="sklearn")
    back = pickle.loads(pickle.dumps(gate))
    np.testing.assert_array_equal(back.model.predict_proba(held), gate.model.predict_proba(held))
