"""The linear kernel as one GEMM, for ``SVC(kernel="precomputed")`` (the gate, fit/gate.py).

Its own module so that scikit-learn is imported only when a gate is fitted, and the estimator
stays picklable (a module-level class)."""

from __future__ import annotations

import numpy as np
from sklearn.base import BaseEstimator, TransformerMixin

__all__ = ["LinearGram"]


class LinearGram(TransformerMixin, BaseEstimator):
    """``x -> (x · x_i)_i`` over the rows ``x_i`` it was fitted on."""

    def fit(self, X, y=None):
        self.X_ = np.asarray(X, dtype=np.float64)
        return self

    def transform(self, X):
        return np.asarray(X, dtype=np.float64) @ self.X_.T
