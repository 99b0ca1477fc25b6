"""The generator margins of spec §10.4, checked on concrete inputs (used by vectors/tests)."""

from __future__ import annotations

import numpy as np

from .apply import Steerer

GATE_MARGIN = 1e-2
NN_RATIO = 1e-3
NN_COPY_GAP = 1e-2


class MarginError(AssertionError):
    """A generated input would make a decision depend on rounding (§10.4)."""


def gate_margins(steerer: Steerer, m: int, H: np.ndarray) -> list[float]:
    """|gate quantity − decision bound| for every gate evaluation the call performs."""
    st = steerer._step(m)
    bound = steerer.platt_bound if steerer.calibration == "platt" else 0.0
    if steerer.aggregation == "token-mean":
        hs = [steerer.token_mean(H)]
    else:
        hs = [H[p].astype(np.float64) for p in steerer.tokens]
    return [abs(steerer.gate_value(st, h) - bound) for h in hs]


def nn_margin_ok(source: np.ndarray, h: np.ndarray) -> bool:
    """Second-best ≥ (1 + 1e-3)·best, and best > 0 or (exact copy and second ≥ 1e-2).

    Exact duplicate source rows count as one candidate (the tie goes to the lowest index).
    """
    d2 = np.einsum("ij,ij->i", source - h, source - h)
    _, first = np.unique(source, axis=0, return_index=True)
    cand = np.sort(d2[first])
    if cand.size < 2:
        return True
    best, second = float(cand[0]), float(cand[1])
    if second < (1.0 + NN_RATIO) * best:
        return False
    if best == 0.0:
        return second >= NN_COPY_GAP
    return True


def check_call_margins(steerer: Steerer, m: int, H: np.ndarray) -> None:
    """Raise MarginError unless the call (step m, block H) keeps the §10.4 margins."""
    H = np.asarray(H, dtype=np.float32).reshape(-1, steerer.d)
    for v in gate_margins(steerer, m, H):
        if not v >= GATE_MARGIN:
            raise MarginError(f"gate decision within {v:.3g} of its bound")
    if steerer.method == "dimas":
        st = steerer._step(m)
        for p in steerer.steered_tokens(m, H):
            if not nn_margin_ok(st.source, H[p].astype(np.float64)):
                raise MarginError(f"nearest neighbour of token {p} is ambiguous")
