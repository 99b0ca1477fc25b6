"""The native gate (steermap.ot.fit_linear_svm_gate, fit_gate(backend="native")) against the
scikit-learn gate on the same folds (issue 13): same SVM iterations, w and b to rounding,
``predict_proba`` within 1e-5 (the issue's bound; measured: ~1e-9, the gap between scikit-learn's
L-BFGS stop and the Newton optimum of the same sigmoid objective); the six-fit scikit-learn path
equal to CalibratedClassifierCV + cross_val_predict (the eleven fits it replaces); errors,
config, CLI and provenance of the backend choice."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from sklearn.calibration import CalibratedClassifierCV
from sklearn.model_selection import StratifiedKFold, cross_val_predict
from sklearn.pipeline import Pipeline
from sklearn.svm import SVC

from steermap_export.errors import ExportError
from steermap_export.fit import FitConfig, GateConfig
from steermap_export.fit.gate import fit_gate, gate_fires
from steermap_export.fit.gram import LinearGram

ot = pytest.importorskip("steermap.ot")


def tails(kind: str, seed: int = 0):
    """(source, target, held-out rows) for the kinds the issue lists."""
    rng = np.random.default_rng(seed)
    if kind == "separable":
        d, n1, n0, shift = 10, 120, 110, 8.0
    elif kind == "overlapping":
        d, n1, n0, shift = 30, 250, 267, 2.0
    elif kind == "d>n":
        d, n1, n0, shift = 300, 60, 70, 1.0
    elif kind == "imbalanced":
        d, n1, n0, shift = 20, 40, 400, 2.0
    elif kind == "duplicated":
        d, n1, n0, shift = 15, 150, 150, 1.5
    elif kind == "large":
        d, n1, n0, shift = 100, 750, 750, 2.0
    else:  # pragma: no cover
        raise AssertionError(kind)
    u = rng.normal(size=d)
    u /= np.linalg.norm(u)
    src = rng.normal(size=(n1, d)) + shift * u
    tgt = rng.normal(size=(n0, d))
    if kind == "duplicated":  # a third of the rows twice, some with the same row in both classes
        src = np.concatenate([src, src[:50]])
        tgt = np.concatenate([tgt, tgt[:50], src[:5]])
    held = np.concatenate([rng.normal(size=(100, d)) + shift * u, rng.normal(size=(100, d))])
    return src, tgt, held


KINDS = ["separable", "overlapping", "d>n", "imbalanced", "duplicated", "large"]


@pytest.mark.parametrize("kind", KINDS)
def test_native_gate_equals_the_sklearn_gate(kind):
    src, tgt, held = tails(kind)
    ref = fit_gate(src, tgt, backend="sklearn", seed=3)
    nat = fit_gate(src, tgt, backend="native", seed=3)
    assert nat.backend == "native" and ref.backend == "sklearn"
    assert nat.converged and ref.converged
    # libsvm's path, step for step: the same number of SMO iterations in every fit
    assert nat.iterations == ref.iterations
    scale = np.max(np.abs(ref.weight))
    np.testing.assert_allclose(nat.weight, ref.weight, rtol=0, atol=1e-9 * scale)
    assert nat.bias == pytest.approx(ref.bias, abs=1e-9 * max(1.0, abs(ref.bias)))
    np.testing.assert_allclose(nat.oof_decision, ref.oof_decision, rtol=0, atol=1e-9)
    assert pytest.approx(ref.A, rel=1e-5) == nat.A
    assert pytest.approx(ref.B, abs=1e-5) == nat.B
    X = np.concatenate([src, tgt, held])
    dp = np.max(np.abs(nat.proba(X) - ref.model.predict_proba(X)[:, 1]))
    assert dp <= 1e-5, f"max |dp| = {dp:.2e}"
    assert nat.oof_accuracy == ref.oof_accuracy
    assert nat.train_accuracy == ref.train_accuracy


def _sklearn_fit(X, y, folds, tol):
    pipe = Pipeline([("gram", LinearGram()), ("svm", SVC(kernel="precomputed", C=0.1, tol=tol))])
    m = CalibratedClassifierCV(pipe, method="sigmoid", ensemble=False, cv=folds)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", category=FutureWarning)
        m.fit(X, y)
    cc = m.calibrated_classifiers_[0]
    svm = cc.estimator.named_steps["svm"]
    w = (svm.dual_coef_ @ X[svm.support_]).ravel()
    return m, w, float(svm.intercept_[0])


@pytest.mark.parametrize("tol", [1e-3, 1e-8])
def test_tolerance_both_sides(tol):
    """At libsvm's eps = 1e-3 both follow one path (equal iterations, equal w); at 1e-8 both
    are near the unique optimum, so they agree whatever the path."""
    src, tgt, held = tails("overlapping", seed=5)
    X = np.concatenate([src, tgt])
    y = np.r_[np.ones(len(src), np.int64), np.zeros(len(tgt), np.int64)]
    folds = StratifiedKFold(5, shuffle=True, random_state=1)
    m, w, b = _sklearn_fit(X, y, folds, tol)
    g = ot.fit_linear_svm_gate(X, y, folds.split(X, y), C=0.1, tol=tol)
    assert g.converged
    assert g.iterations[-1] == int(m.calibrated_classifiers_[0].estimator.named_steps["svm"].n_iter_[0])
    np.testing.assert_allclose(g.weight, w, rtol=0, atol=1e-9 * np.max(np.abs(w)))
    dp = np.max(np.abs(g.predict_proba(held) - m.predict_proba(held)[:, 1]))
    assert dp <= 1e-5


def test_sklearn_six_fits_equal_the_eleven_fits():
    """fit_gate(backend="sklearn") keeps the calibration's out-of-fold values for the accuracy:
    the numbers of CalibratedClassifierCV + a second cross_val_predict, bit for bit."""
    src, tgt, held = tails("overlapping", seed=2)
    gate = fit_gate(src, tgt, backend="sklearn", seed=4, C=0.1, cv=5)
    X = np.concatenate([src, tgt])
    y = np.r_[np.ones(len(src), np.int64), np.zeros(len(tgt), np.int64)]
    folds = StratifiedKFold(5, shuffle=True, random_state=4)
    m, w, b = _sklearn_fit(X, y, folds, 1e-3)
    cal = m.calibrated_classifiers_[0].calibrators[0]
    np.testing.assert_array_equal(gate.weight, w)
    assert gate.bias == b
    assert (float(cal.a_), float(cal.b_)) == (gate.A, gate.B)
    np.testing.assert_array_equal(gate.model.predict_proba(held), m.predict_proba(held))
    pipe = Pipeline([("gram", LinearGram()), ("svm", SVC(kernel="precomputed", C=0.1))])
    s_oof = cross_val_predict(pipe, X, y, cv=folds, method="decision_function")
    np.testing.assert_array_equal(gate.oof_decision, s_oof)
    assert gate.oof_accuracy == float(np.mean(gate_fires(gate.A * s_oof + gate.B) == (y == 1)))
    assert len(gate.iterations) == 6


@pytest.mark.parametrize("backend", ["native", "sklearn"])
def test_gate_errors(backend):
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(20, 4)), rng.normal(size=(20, 4))
    with pytest.raises(ExportError) as e:
        fit_gate(a, b[:0], backend=backend)
    assert e.value.code == "single_class"
    with pytest.raises(ExportError) as e:
        fit_gate(a, b[:3], backend=backend)
    assert e.value.code == "too_few_samples"
    with pytest.raises(ExportError) as e:
        fit_gate(a, b, backend="liblinear")
    assert e.value.code == "invalid_argument"


def test_native_gate_errors_are_typed():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(20, 4)), rng.normal(size=(20, 4))
    bad = a.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ExportError) as e:
        fit_gate(bad, b, backend="native")
    assert e.value.code == "input_non_finite"


def test_gate_backend_config_cli_and_provenance(tmp_path):
    from steermap_export.cli import build_parser
    from steermap_export.data import make_synthetic
    from steermap_export.fit import fit_artifact

    assert FitConfig().gate.backend == "native"
    with pytest.raises(ExportError) as e:
        FitConfig(gate=GateConfig(backend="torch"))
    assert e.value.code == "invalid_argument"
    assert FitConfig.from_kwargs(gate_backend="sklearn").gate.backend == "sklearn"
    ns = build_parser().parse_args(
        ["fit", "--input", "x.npz", "--output", "y.steermap", "--direction", "decrease", "--gate.backend", "sklearn"]
    )
    assert vars(ns)["gate.backend"] == "sklearn"
    data = make_synthetic(d=16, num_steps=2, episodes_per_task=4, frames=20, seed=0)
    provs = {}
    for backend in ("native", "sklearn"):
        art = fit_artifact(
            data,
            direction="decrease",
            method="mean-difference",
            gate_backend=backend,
            created_at="2026-01-01T00:00:00Z",
        )
        provs[backend] = art.manifest["provenance"]
    for backend, prov in provs.items():
        g = prov["gate"]
        assert g["backend"] == backend
        assert g["converged"] is True
        assert len(g["iterations"]) == 2 and all(len(it) == 6 and min(it) > 0 for it in g["iterations"])
    assert provs["native"]["gate"]["iterations"] == provs["sklearn"]["gate"]["iterations"]
    assert provs["native"]["gate_accuracy"] == provs["sklearn"]["gate_accuracy"]
