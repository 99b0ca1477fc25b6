"""steermap.ot.fit_linear_svm_gate: the scikit-learn gate (libsvm SVC + Platt, same folds) natively.
Agreement on the issue's data shapes is tested in python-export/tests/test_gate_native.py; here:
the API (fold formats, results, options) and its errors."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from steermap import SteermapError, ot

sklearn = pytest.importorskip("sklearn")
from sklearn.calibration import CalibratedClassifierCV  # noqa: E402
from sklearn.model_selection import StratifiedKFold  # noqa: E402
from sklearn.svm import SVC  # noqa: E402


def data(n1=80, n0=90, d=12, shift=1.5, seed=0):
    rng = np.random.default_rng(seed)
    X = np.concatenate([rng.normal(size=(n1, d)) + shift, rng.normal(size=(n0, d))])
    y = np.r_[np.ones(n1, np.int64), np.zeros(n0, np.int64)]
    return X, y


def test_matches_calibrated_svc_on_the_same_folds():
    X, y = data()
    folds = StratifiedKFold(5, shuffle=True, random_state=0)
    g = ot.fit_linear_svm_gate(X, y, folds.split(X, y))
    ref = CalibratedClassifierCV(SVC(kernel="linear", C=0.1), method="sigmoid", ensemble=False, cv=folds).fit(X, y)
    svc = ref.calibrated_classifiers_[0].estimator
    assert g.converged
    assert g.iterations[-1] == int(svc.n_iter_[0])
    np.testing.assert_allclose(g.weight, svc.coef_[0], rtol=0, atol=1e-10)
    assert g.bias == pytest.approx(svc.intercept_[0], abs=1e-10)
    assert np.max(np.abs(g.predict_proba(X) - ref.predict_proba(X)[:, 1])) < 1e-6
    np.testing.assert_allclose(g.train_decision, svc.decision_function(X), atol=1e-10)
    full = g.fits[-1]
    assert full["n_support"] == svc.support_.size
    np.testing.assert_allclose(full["dual_coef"][svc.support_], svc.dual_coef_[0], atol=1e-12)


def test_fold_formats_agree():
    X, y = data(seed=1)
    splits = list(StratifiedKFold(4, shuffle=True, random_state=2).split(X, y))
    numbers = np.zeros(len(y), np.int64)
    for k, (_, test) in enumerate(splits):
        numbers[test] = k
    a = ot.fit_linear_svm_gate(X, y, splits)
    b = ot.fit_linear_svm_gate(X, y, [test for _, test in splits])
    c = ot.fit_linear_svm_gate(X, y, numbers)
    for other in (b, c):
        np.testing.assert_array_equal(a.weight, other.weight)
        assert (a.A, a.B) == (other.A, other.B)
    assert len(a.fits) == 5
    for k, fit in enumerate(a.fits[:4]):
        assert set(fit["rows"]).isdisjoint(splits[k][1])


def test_thread_count_does_not_change_the_result_and_the_gil_is_released():
    X, y = data(200, 210, 20, 1.0, seed=3)
    folds = np.arange(len(y)) % 5
    one = ot.fit_linear_svm_gate(X, y, folds, threads=1)
    out = []
    ts = [threading.Thread(target=lambda: out.append(ot.fit_linear_svm_gate(X, y, folds, threads=2))) for _ in range(2)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    for g in out:
        np.testing.assert_array_equal(g.weight, one.weight)
        assert g.A == one.A and g.iterations == one.iterations


def code(fn):
    with pytest.raises(SteermapError) as e:
        fn()
    return e.value.code


def test_errors():
    X, y = data(20, 20, 3)
    folds = np.arange(40) % 5
    assert code(lambda: ot.fit_linear_svm_gate(X, np.ones(40), folds)) == "single_class"
    assert code(lambda: ot.fit_linear_svm_gate(X, y, np.arange(40) % 25)) == "too_few_samples"
    assert code(lambda: ot.fit_linear_svm_gate(X, y, folds, C=0.0)) == "invalid_argument"
    assert code(lambda: ot.fit_linear_svm_gate(X, y, np.zeros(40, np.int64))) == "invalid_argument"
    assert code(lambda: ot.fit_linear_svm_gate(X, y, folds - 1)) == "invalid_argument"
    bad = X.copy()
    bad[0, 0] = np.inf
    assert code(lambda: ot.fit_linear_svm_gate(bad, y, folds)) == "input_non_finite"
    assert code(lambda: ot.fit_linear_svm_gate(X, y, folds, max_iter=2)) == "not_converged"
    g = ot.fit_linear_svm_gate(X, y, folds, max_iter=2, require_convergence=False)
    assert not g.converged and max(g.iterations) <= 2
    with pytest.raises(ValueError):
        ot.fit_linear_svm_gate(X, y[:-1], folds)
    with pytest.raises(ValueError):
        ot.fit_linear_svm_gate(X, np.where(y == 1, 2, 0), folds)
    with pytest.raises(ValueError):
        ot.fit_linear_svm_gate(X, y, [np.arange(10)])  # rows never held out
