"""The DiMaS feature filter: a linear SVM with Platt-calibrated probabilities.

Fitted as ``CalibratedClassifierCV(SVC(kernel="linear", C=0.1), method="sigmoid",
ensemble=False)`` -- the supported replacement for ``SVC(probability=True)``
(deprecated in scikit-learn 1.9): out-of-fold decision values are calibrated
with Platt's sigmoid, then the SVM is refitted on all rows. Labels are
1 = SOURCE tail (where the gate must fire), 0 = target tail, so the stored
parameters reproduce scikit-learn's ``predict_proba[:, 1]`` exactly::

    s = w·h + b                          (SVC.decision_function)
    p_source = 1 / (1 + exp(A·s + B))    (_SigmoidCalibration: expit(-(a_·s + b_)))

which is the artifact's gate (spec §6.2) with (A, B) = (a_, b_).

The SVM runs on a precomputed Gram matrix (``LinearGram``: ``K = X X^T``, one GEMM per
fit, fit/gram.py) -- the same problem libsvm solves for ``kernel="linear"``, whose row-by-row dot products
are the gate's cost at d = 720 (benchmarks/gate.py) -- and ``w = dual_coef_ @ X[support_]`` is
what ``SVC(kernel="linear").coef_`` computes.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np

from ..errors import ExportError

__all__ = ["LinearGate", "fit_gate", "gate_fires", "gate_proba"]


@dataclass
class LinearGate:
    weight: np.ndarray  # [d] float64
    bias: float
    A: float
    B: float
    train_accuracy: float | None = None
    oof_accuracy: float | None = None
    model: object = field(default=None, repr=False)  # the fitted CalibratedClassifierCV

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


def fit_gate(
    X_source,
    X_target,
    *,
    C: float = 0.1,
    cv: int = 5,
    seed: int = 0,
    threshold: float = 0.5,
    oof_accuracy: bool = True,
) -> LinearGate:
    """Fit the gate on source (label 1) vs target (label 0) rows.

    ``oof_accuracy``: also compute the out-of-fold accuracy (the gate decision
    with the final (A, B) applied to decision values of SVMs that did not see
    the row; same folds as the calibration) -- costs ``cv`` more SVM fits.
    """
    from sklearn.calibration import CalibratedClassifierCV
    from sklearn.model_selection import cross_val_predict

    Xs = np.asarray(X_source, dtype=np.float64)
    Xt = np.asarray(X_target, dtype=np.float64)
    check_gate_inputs(len(Xs), len(Xt), cv)
    X = np.concatenate([Xs, Xt])
    y = np.concatenate([np.ones(len(Xs), dtype=np.int64), np.zeros(len(Xt), dtype=np.int64)])
    model = CalibratedClassifierCV(_svc(C), method="sigmoid", ensemble=False, cv=_cv(cv, seed))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", category=FutureWarning)
        model.fit(X, y)
    cc = model.calibrated_classifiers_[0]
    cal = cc.calibrators[0]
    if list(model.classes_) != [0, 1] or len(cc.calibrators) != 1:  # pragma: no cover
        raise ExportError("solver_failed", f"unexpected calibrated classifier layout (classes {model.classes_})")
    weight, bias = _weights(cc.estimator, X)
    gate = LinearGate(
        weight=weight,
        bias=bias,
        A=float(cal.a_),
        B=float(cal.b_),
        model=model,
    )
    if not (
        np.all(np.isfinite(gate.weight))
        and math.isfinite(gate.bias)
        and math.isfinite(gate.A)
        and math.isfinite(gate.B)
    ):
        raise ExportError("solver_failed", "the gate SVM or its calibration produced non-finite parameters")
    gate.train_accuracy = gate.accuracy(Xs, Xt, threshold)
    if oof_accuracy:
        s_oof = cross_val_predict(_svc(C), X, y, cv=_cv(cv, seed), method="decision_function")
        fired = gate_fires(gate.A * s_oof + gate.B, threshold)
        gate.oof_accuracy = float(np.mean(fired == (y == 1)))
    return gate
