"""The paper's linear baselines (DiMaS appendix "Baseline Details").

* mean-difference: T(h) = h + (mu_target - mu_source)
* regression: ridge phi_hat(h) = w·h + b fitted on ALL training representations;
  T(h) = h + (s* - phi_hat(h)) w / ||w||^2 with s* = q_low (decrease) or
  q_high (increase) -- stored as spec §6.4 ``regression.*`` tensors.
"""

from __future__ import annotations

import numpy as np

from ..errors import ExportError

__all__ = ["mean_difference", "fit_ridge", "regression_target"]


def mean_difference(X_source, X_target) -> np.ndarray:
    """shift = mean(target tail) - mean(source tail), in f64."""
    Xs = np.asarray(X_source, dtype=np.float64)
    Xt = np.asarray(X_target, dtype=np.float64)
    return Xt.mean(axis=0) - Xs.mean(axis=0)


def fit_ridge(X, phi, *, alpha: float = 1.0, standardize: bool = False) -> tuple[np.ndarray, float]:
    """``sklearn.linear_model.Ridge(alpha)`` on raw h (the paper's FM/VLM regression
    baselines) or, with ``standardize``, on StandardScaler(h) (the authors' OT-script
    pipeline) with the scaler folded back so that (w, b) act on raw h:
    w = w_z / sigma, b = b_z - sum(w_z * mu / sigma)."""
    from sklearn.linear_model import Ridge

    X = np.asarray(X, dtype=np.float64)
    y = np.asarray(phi, dtype=np.float64)
    if standardize:
        from sklearn.preprocessing import StandardScaler

        sc = StandardScaler().fit(X)
        reg = Ridge(alpha=alpha).fit(sc.transform(X), y)
        w = reg.coef_ / sc.scale_
        b = float(reg.intercept_ - np.dot(reg.coef_, sc.mean_ / sc.scale_))
    else:
        reg = Ridge(alpha=alpha).fit(X, y)
        w, b = np.asarray(reg.coef_, dtype=np.float64), float(reg.intercept_)
    if not np.all(np.isfinite(w)) or not np.isfinite(b):
        raise ExportError("solver_failed", "ridge regression produced non-finite weights")
    if float(np.dot(w.astype(np.float32).astype(np.float64), w.astype(np.float32).astype(np.float64))) == 0.0:
        raise ExportError("solver_failed", "ridge regression weight is zero: the feature is not predictable from h")
    return w, b


def regression_target(direction: str, q_low: float, q_high: float) -> float:
    return float(q_low if direction == "decrease" else q_high)
