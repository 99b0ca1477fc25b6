"""Native linear-SVM gate (re-exported as ``steermap.ot.fit_linear_svm_gate``).

The exporter's gate, ``CalibratedClassifierCV(SVC(kernel="linear", C), method="sigmoid",
ensemble=False, cv=folds)`` of scikit-learn, fitted in Rust (``steermap_ot::gate``): one Gram
matrix ``X Xᵀ`` (GEMM, held in float32 as libsvm holds ``Q``), libsvm's SMO (second-order
working-set selection, shrinking, stopping rule ``m(α) − M(α) < eps``) on each fold's rows and
then on every row, and Platt's sigmoid fitted to the out-of-fold decision values with
scikit-learn's objective (smoothed targets, Newton with line search to its optimum). The folds
are the caller's: pass ``StratifiedKFold(...).split`` output (or a fold number per row) and the
fit uses exactly those folds.

Errors: :class:`steermap.SteermapError` with ``.code`` ``invalid_argument`` (shapes, folds,
options), ``input_non_finite``, ``single_class``, ``too_few_samples`` (fewer rows of a class
than folds, or a fold whose training rows have one class), ``not_converged`` (an SVM reached
``max_iter`` with ``require_convergence=True``) or ``solver_failed``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from . import _native

__all__ = ["LinearSvmGate", "fit_linear_svm_gate"]


class LinearSvmGate(NamedTuple):
    """A fitted gate: ``s = x·weight + bias``, ``p(label 1) = 1 / (1 + exp(A·s + B))``.

    ``fits``: one dict per SVM fit, the folds in order and then the fit on every row, with
    ``rows``, ``dual_coef`` (``α_i ỹ_i`` per training row, ỹ = +1 for label 1), ``intercept``,
    ``iterations`` (scikit-learn's ``n_iter_``), ``gap`` (``m(α) − M(α)`` at the end),
    ``objective``, ``n_support``, ``converged``.
    """

    weight: np.ndarray
    bias: float
    A: float
    B: float
    train_decision: np.ndarray
    oof_decision: np.ndarray
    converged: bool
    fits: list[dict[str, Any]]
    platt_iterations: int

    @property
    def iterations(self) -> list[int]:
        """SMO iterations per fit (folds, then every row)."""
        return [int(f["iterations"]) for f in self.fits]

    def decision_function(self, X) -> np.ndarray:
        return np.asarray(X, dtype=np.float64) @ self.weight + self.bias

    def predict_proba(self, X) -> np.ndarray:
        """``p(label 1)`` per row (scikit-learn's ``predict_proba(X)[:, 1]``)."""
        return 1.0 / (1.0 + np.exp(self.A * self.decision_function(X) + self.B))


def _fold_numbers(folds, n: int) -> np.ndarray:
    if isinstance(folds, np.ndarray) and folds.ndim == 1 and folds.dtype.kind in "iu":
        return np.ascontiguousarray(folds, dtype=np.int64)
    out = np.full(n, -1, dtype=np.int64)
    for k, split in enumerate(folds):
        test = np.asarray(split[1] if isinstance(split, tuple) else split, dtype=np.int64)
        if test.size and (test.min() < 0 or test.max() >= n):
            raise ValueError(f"fold {k} holds out row indices outside 0..{n - 1}")
        if np.any(out[test] >= 0):
            raise ValueError(f"fold {k} holds out a row another fold already holds out")
        out[test] = k
    if np.any(out < 0):
        raise ValueError(f"the folds leave {int(np.sum(out < 0))} rows never held out")
    return out


def fit_linear_svm_gate(
    X,
    y,
    folds,
    *,
    C: float = 0.1,
    tol: float = 1e-3,
    shrinking: bool = True,
    max_iter: int = 100_000_000,
    require_convergence: bool = True,
    threads: int = 0,
) -> LinearSvmGate:
    """Fit the gate on rows ``X`` (n, d) with labels ``y`` (1 = the class whose probability is
    modelled, 0 = the other) and cross-validation ``folds``.

    ``folds``: an iterable of ``(train, test)`` index pairs (``StratifiedKFold.split``) or of
    test index arrays, each row held out exactly once; or an int array with the fold number of
    each row. ``C``, ``tol``, ``shrinking``, ``max_iter`` are ``SVC``'s (``max_iter`` bounds each
    SVM fit; reaching it is a ``not_converged`` error unless ``require_convergence=False``).
    ``threads=0`` uses every core, or ``$STEERMAP_NUM_THREADS`` (the SVM fits run in parallel; the result does not depend on
    it). The GIL is released while the gate is fitted.
    """
    X = np.ascontiguousarray(X, dtype=np.float64)
    if X.ndim != 2:
        raise ValueError(f"X must be a 2-D array, got shape {X.shape}")
    y = np.asarray(y)
    if y.shape != (X.shape[0],):
        raise ValueError(f"y must have shape ({X.shape[0]},), got {y.shape}")
    if not np.all((y == 0) | (y == 1)):
        raise ValueError("y must hold labels 0 and 1")
    labels = np.ascontiguousarray(y == 1, dtype=np.bool_)
    fold_numbers = _fold_numbers(folds, X.shape[0])
    res = _native.ot_fit_linear_svm_gate(
        X,
        labels,
        fold_numbers,
        float(C),
        float(tol),
        bool(shrinking),
        int(max_iter),
        bool(require_convergence),
        int(threads),
    )
    return LinearSvmGate(
        weight=res["weight"],
        bias=float(res["bias"]),
        A=float(res["A"]),
        B=float(res["B"]),
        train_decision=res["train_decision"],
        oof_decision=res["oof_decision"],
        converged=bool(res["converged"]),
        fits=list(res["fits"]),
        platt_iterations=int(res["platt_iterations"]),
    )
