"""Feature tails: the source and target sets of a fit.

Tails (DiMaS §3.2, thresholds from the *training* rows only)::

    q_low  = quantile(phi_train, tau)        q_high = quantile(phi_train, 1 - tau)
    low    = {phi <  q_low}   (default, as the authors' code: ``feature < low_thresh``)
           = {phi <= q_low}   (``low_rule="le"``, as the paper's equation)
    high   = {phi >  q_high}

``np.quantile`` with its default linear interpolation, as the authors' code.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ExportError

__all__ = ["Tails", "apply_tails", "compute_tails"]


@dataclass
class Tails:
    tau: float
    q_low: float
    q_high: float
    low_rule: str
    low: np.ndarray  # indices into the rows given to compute_tails, increasing
    high: np.ndarray


def compute_tails(phi: np.ndarray, tau: float = 0.25, low_rule: str = "lt") -> Tails:
    """Thresholds and tail indices of the feature values ``phi`` (training rows)."""
    tau = float(tau)
    if not (0.0 < tau <= 0.5) or not np.isfinite(tau):
        raise ExportError("invalid_argument", f"tau must be in (0, 0.5], got {tau}")
    if low_rule not in ("lt", "le"):
        raise ExportError("invalid_argument", f"low_rule must be 'lt' or 'le', got {low_rule!r}")
    phi = np.asarray(phi, dtype=np.float64)
    if phi.size == 0:
        raise ExportError("too_few_samples", "no training rows to compute feature quantiles on")
    q_low = float(np.quantile(phi, tau))
    q_high = float(np.quantile(phi, 1.0 - tau))
    low, high = apply_tails(phi, q_low, q_high, low_rule)
    return Tails(tau, q_low, q_high, low_rule, low, high)


def apply_tails(phi, q_low, q_high, low_rule="lt"):
    """(low, high) row indices of ``phi`` for given thresholds (the held-out rows use the training ones)."""
    phi = np.asarray(phi, dtype=np.float64)
    low_mask = phi <= q_low if low_rule == "le" else phi < q_low
    return np.flatnonzero(low_mask), np.flatnonzero(phi > q_high)
