"""The DiMaS feature filter: a linear SVM with Platt-calibrated probabilities.

Fitted as ``CalibratedClassifierCV(SVC(kernel="linear", C=0.1), method="sigmoid",
ensemble=False)`` -- the supported replacement for ``SVC(probability=True)``
(deprecated in scikit-learn 1.9): out-of-fold decision values are calibrated
with Platt's sigmoid, then the SVM is refitted on all rows. Labels are
1 = SOURCE tail (where the gate must fire), 0 = target tail, so the stored
parameters reproduce scikit-learn's ``predict_proba[:, 1]``::

    s = w·h + b                          (SVC.decision_function)
    p_source = 1 / (1 + exp(A·s + B))    (_SigmoidCalibration: expit(-(a_·s + b_)))

which is the artifact's gate (spec §6.2) with (A, B) = (a_, b_).

Two backends fit the same model on the same folds (``StratifiedKFold(cv, shuffle=True,
random_state=seed)``, always made here by scikit-learn):

* ``"native"`` (default): ``steermap.ot.fit_linear_svm_gate`` -- one Gram GEMM, libsvm's SMO
  (same working-set rule, shrinking, float32 ``Q``, stopping rule and bias, so the same
  iterations) on each fold and on all rows in Rust, Platt's objective minimised by Newton.
* ``"sklearn"``: libsvm through scikit-learn on a precomputed Gram matrix (``LinearGram``,
  fit/gram.py), the reference. Six SVM fits: one per fold, whose out-of-fold decision values
  serve both the calibration and the out-of-fold accuracy, and one on all rows -- the numbers
  ``CalibratedClassifierCV`` + a second ``cross_val_predict`` gave with eleven.

Both record the SVM iterations per fit and whether every fit converged.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np

from ..errors import ExportError

__all__ = ["GATE_BACKENDS", "LinearGate", "fit_gate", "gate_fires", "gate_proba"]

#: the gate fitters: Rust (steermap.ot) and scikit-learn (the reference)
GATE_BACKENDS = ("native", "sklearn")


@dataclass
class LinearGate:
    weight: np.ndarray  # [d] float64
    bias: float
    A: float
    B: float
    train_accuracy: float | None = None
    oof_accuracy: float | None = None
    backend: str = "sklearn"
    iterations: list[int] | None = None  # SVM iterations per fit: the folds, then all rows
    converged: bool | None = None
    oof_decision: np.ndarray | None = field(default=None, repr=False)  # out-of-fold s per row
    #: sklearn: the fitted calibrated classifier (``predict_proba``); native: None
    model: object = field(default=None, repr=False)

    def score(self, X) -> np.ndarray:
        return np.asarray(X, dtype=np.float64) @ self.weight + self.bias

    def proba(self, X) -> np.ndarray:
        """p_source per row (spec §6.2, scikit-learn's Platt form)."""
        z = self.A * self.score(X) + self.B
        return 1.0 / (1.0 + np.exp(z))

    def fires(self, X, threshold: float = 0.5) -> np.ndarray:
        return gate_fires(self.A * self.score(X) + self.B, threshold)

    def accuracy(self, X_source, X_target, threshold: float = 0.5) -> float | None:
        n = len(X_source) + len(X_target)
        if n == 0:
            return None
        hits = 0
        if len(X_source):
            hits += int(self.fires(X_source, threshold).sum())
        if len(X_target):
            hits += int((~self.fires(X_target, threshold)).sum())
        return hits / n


def gate_fires(platt_value, threshold: float = 0.5) -> np.ndarray:
    """fires iff A·s + B < ln(1/t − 1) (spec §6.2)."""
    return np.asarray(platt_value) < math.log(1.0 / threshold - 1.0)


def gate_proba(weight, bias, A, B, X) -> np.ndarray:
    s = np.asarray(X, dtype=np.float64) @ np.asarray(weight, dtype=np.float64) + float(bias)
    return 1.0 / (1.0 + np.exp(A * s + B))


def check_gate_inputs(n_source: int, n_target: int, cv: int) -> None:
    if n_source == 0 or n_target == 0:
        raise ExportError(
            "single_class",
            f"the gate training set has only one class (source {n_source} rows, target {n_target} rows)",
        )
    if min(n_source, n_target) < cv:
        raise ExportError(
            "too_few_samples",
            f"the gate's {cv}-fold Platt calibration needs >= {cv} rows per class "
            f"(source {n_source}, target {n_target})",
        )


def _cv(cv: int, seed: int):
    from sklearn.model_selection import StratifiedKFold

    return StratifiedKFold(n_splits=cv, shuffle=True, random_state=seed)


def _svc(C: float):
    """``SVC(kernel="linear", C)`` as libsvm on a precomputed Gram matrix: same SVM, one GEMM."""
    from sklearn.pipeline import Pipeline
    from sklearn.svm import SVC

    from .gram import LinearGram

    return Pipeline([("gram", LinearGram()), ("svm", SVC(kernel="precomputed", C=C))])


def _weights(pipe, X) -> tuple[np.ndarray, float]:
    """(w, b) of the fitted pipeline: ``w = dual_coef_ @ X[support_]`` (SVC.coef_ for a linear kernel)."""
    svm = pipe.named_steps["svm"]
    w = np.asarray(svm.dual_coef_, dtype=np.float64) @ X[svm.support_]
    return w.reshape(-1).copy(), float(np.asarray(svm.intercept_).reshape(-1)[0])


def _fit_sklearn(X, y, C: float, folds) -> tuple[LinearGate, np.ndarray]:
    """What ``CalibratedClassifierCV(ensemble=False).fit`` does, with the out-of-fold decision
    values kept: ``cross_val_predict``'s loop (a clone per fold, fitted on its training rows,
    scoring its held-out rows), the SVM on all rows, ``_fit_calibrator`` on the values."""
    from sklearn.base import clone
    from sklearn.calibration import _fit_calibrator

    s_oof = np.zeros(len(y), dtype=np.float64)
    iterations = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", category=FutureWarning)
        for train, test in folds:
            est = clone(_svc(C)).fit(X[train], y[train])
            s_oof[test] = est.decision_function(X[test])
            iterations.append(int(np.asarray(est.named_steps["svm"].n_iter_).reshape(-1)[0]))
        est = clone(_svc(C)).fit(X, y)
    iterations.append(int(np.asarray(est.named_steps["svm"].n_iter_).reshape(-1)[0]))
    classes = np.array([0, 1])
    model = _fit_calibrator(est, s_oof.reshape(-1, 1), y, classes, "sigmoid", xp=np)
    cal = model.calibrators[0]
    weight, bias = _weights(est, X)
    gate = LinearGate(
        weight=weight,
        bias=bias,
        A=float(cal.a_),
        B=float(cal.b_),
        backend="sklearn",
        iterations=iterations,
        # libsvm's max_iter is unlimited in SVC: every fit ran to its stopping rule
        converged=True,
        model=model,
    )
    return gate, s_oof


def _fit_native(X, y, C: float, folds) -> tuple[LinearGate, np.ndarray]:
    import steermap

    from .transport import _native_ot

    native = _native_ot()
    try:
        res = native.fit_linear_svm_gate(X, y, folds, C=C)
    except steermap.SteermapError as e:
        known = ("single_class", "too_few_samples", "input_non_finite", "invalid_argument")
        raise ExportError(e.code if e.code in known else "solver_failed", f"native gate: {e}") from e
    gate = LinearGate(
        weight=np.asarray(res.weight, dtype=np.float64),
        bias=float(res.bias),
        A=float(res.A),
        B=float(res.B),
        backend="native",
        iterations=res.iterations,
        converged=bool(res.converged),
    )
    return gate, np.asarray(res.oof_decision, dtype=np.float64)


def fit_gate(
    X_source,
    X_target,
    *,
    C: float = 0.1,
    cv: int = 5,
    seed: int = 0,
    threshold: float = 0.5,
    oof_accuracy: bool = True,
    backend: str = "native",
) -> LinearGate:
    """Fit the gate on source (label 1) vs target (label 0) rows.

    ``oof_accuracy``: also report the out-of-fold accuracy (the gate decision with the final
    (A, B) applied to the decision values of the fold SVMs that did not see the row; the same
    values the calibration used, so it costs nothing). ``backend``: ``"native"`` or
    ``"sklearn"`` (:data:`GATE_BACKENDS`).
    """
    if backend not in GATE_BACKENDS:
        raise ExportError("invalid_argument", f"gate backend must be one of {GATE_BACKENDS}, got {backend!r}")
    Xs = np.asarray(X_source, dtype=np.float64)
    Xt = np.asarray(X_target, dtype=np.float64)
    check_gate_inputs(len(Xs), len(Xt), cv)
    X = np.concatenate([Xs, Xt])
    y = np.concatenate([np.ones(len(Xs), dtype=np.int64), np.zeros(len(Xt), dtype=np.int64)])
    folds = list(_cv(cv, seed).split(X, y))
    gate, s_oof = (_fit_native if backend == "native" else _fit_sklearn)(X, y, C, folds)
    if not (
        np.all(np.isfinite(gate.weight))
        and math.isfinite(gate.bias)
        and math.isfinite(gate.A)
        and math.isfinite(gate.B)
    ):
        raise ExportError("solver_failed", "the gate SVM or its calibration produced non-finite parameters")
    gate.oof_decision = s_oof
    gate.train_accuracy = gate.accuracy(Xs, Xt, threshold)
    if oof_accuracy:
        fired = gate_fires(gate.A * s_oof + gate.B, threshold)
        gate.oof_accuracy = float(np.mean(fired == (y == 1)))
    return gate
