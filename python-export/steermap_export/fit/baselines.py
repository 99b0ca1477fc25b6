"""The paper's linear baselines (DiMaS appendix "Baseline Details").

* mean-difference: T(h) = h + (mu_target - mu_source)
* regression: ridge phi_hat(h) = w·h + b fitted on ALL training representations;
  T(h) = h + (s* - phi_hat(h)) w / ||w||^2 with s* = q_low (decrease) or
  q_high (increase) -- stored as spec §6.4 ``regression.*`` tensors.
"""

from __future__ import annotations

import numpy as np

from ..errors import ExportError

__all__ = [
    "fit_ridge",
    "mean_difference",
    "random_direction_control",
    "regression_target",
    "shuffle_feature_labels",
    "target_mean_control",
]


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


# ---------------------------------------------------------------- null / mechanism controls
# Not methods of the paper: artifacts built from a fitted one to test what an effect is made
# of. Each stays a valid artifact of an existing method (so every runtime applies it) and says
# what it is in ``provenance.control``.


def _copy(artifact):
    import copy

    from ..reference import Artifact

    return Artifact(copy.deepcopy(artifact.manifest), {k: np.array(v, copy=True) for k, v in artifact.tensors.items()})


def target_mean_control(artifact):
    """CONTROL: a DiMaS artifact whose every image is the target-tail mean of its step, same
    gate and alpha, plan dropped: ``h <- (1 - a) h + a mean(target)`` where the gate fires.
    Tests whether a DiMaS effect is more than a gated blend toward the target mean (what a
    low-rank plan that collapses every image onto one point does). Needs stored target samples."""
    if artifact.manifest.get("method") != "dimas":
        raise ExportError("invalid_argument", "target_mean_control needs a dimas artifact")
    out = _copy(artifact)
    n = artifact.manifest["target"]["num_steps"]
    for m in range(n):
        tgt = out.tensors.get(f"steps.{m}.target")
        if tgt is None:
            raise ExportError(
                "invalid_argument", "target_mean_control needs the target samples (fit with plan storage)"
            )
        img = out.tensors[f"steps.{m}.image"]
        mu = np.asarray(tgt, dtype=np.float64).mean(axis=0)
        out.tensors[f"steps.{m}.image"] = np.ascontiguousarray(np.broadcast_to(mu, img.shape), dtype=img.dtype)
        for k in [k for k in out.tensors if k.startswith(f"steps.{m}.plan.")]:
            del out.tensors[k]
    out.manifest["map"]["plan"] = "none"
    out.manifest["provenance"]["control"] = {
        "kind": "target-mean",
        "what": "every image replaced by the mean of the step's stored target samples; plan dropped",
        "from_solver": artifact.manifest["provenance"].get("solver", {}).get("name"),
    }
    return out


def random_direction_control(artifact, seed: int = 0):
    """CONTROL (null): a mean-difference artifact whose shift at each step is a uniformly random
    direction with the fitted shift's norm; same gate. Any effect it has is what a perturbation
    of that size does whatever its direction."""
    if artifact.manifest.get("method") != "mean-difference":
        raise ExportError("invalid_argument", "random_direction_control needs a mean-difference artifact")
    out = _copy(artifact)
    rng = np.random.default_rng(seed)
    for m in range(artifact.manifest["target"]["num_steps"]):
        shift = np.asarray(out.tensors[f"steps.{m}.shift"], dtype=np.float64)
        u = rng.standard_normal(shift.shape)
        u *= np.linalg.norm(shift) / np.linalg.norm(u)
        out.tensors[f"steps.{m}.shift"] = u.astype(np.float32)
    out.manifest["provenance"]["control"] = {
        "kind": "random-direction",
        "what": "each step's shift replaced by a random direction of the same norm (numpy default_rng(seed))",
        "seed": int(seed),
    }
    return out


def shuffle_feature_labels(data, seed: int = 0):
    """CONTROL (null) input: a copy of ``StepData`` whose action rows are permuted (numpy
    ``default_rng(seed)``), so the feature tails are random frames; fitting DiMaS on it gives a
    map and gate of the same form that encode no behaviour."""
    import dataclasses

    perm = np.random.default_rng(seed).permutation(data.num_rows)
    meta = dict(data.meta)
    meta["control"] = f"feature labels shuffled (action rows permuted, seed {seed})"
    return dataclasses.replace(data, action=np.asarray(data.action)[perm], meta=meta, _validated=False)
