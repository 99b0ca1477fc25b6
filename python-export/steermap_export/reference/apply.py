"""The runtime (spec §6): gate, aggregation and maps, computed in f64, returned as f32."""

from __future__ import annotations

import math
import numbers

import numpy as np

from .artifact import Artifact
from .errors import ErrorCode, SteermapError

BLOCK_DTYPES = "float32 (float16 and bfloat16 are widened to float32, exactly)"


def block_arg(hidden) -> np.ndarray:
    """``hidden`` as a float32 array, or a ``TypeError`` naming what is expected.

    Binding behaviour, not format (docs/python-binding.md "Argument types"): a numpy array of
    float32, float16 or bfloat16 (ml_dtypes); anything else (float64, integers, lists, strings)
    is a type error, never a silent conversion. Checked before the §6.1 checks, as the native
    binding does.
    """
    if not isinstance(hidden, np.ndarray):
        raise TypeError(f"hidden must be a numpy.ndarray of {BLOCK_DTYPES}, got {type(hidden).__name__}")
    if hidden.dtype == np.float32:
        return hidden
    if hidden.dtype == np.float16 or (hidden.dtype.itemsize == 2 and hidden.dtype.name == "bfloat16"):
        return hidden.astype(np.float32)
    raise TypeError(f"hidden must be a numpy.ndarray of {BLOCK_DTYPES}, got an array of dtype {hidden.dtype}")


class _Step:
    __slots__ = ("w", "b", "A", "B", "source", "image", "shift", "rw", "rb", "rt", "rnorm2")


class Steerer:
    """Applies a decoded artifact to blocks of activations (§6).

    ``apply`` never mutates its input; it returns a new float32 ``(n_tokens, d)`` array and the
    steered token positions.
    """

    def __init__(self, artifact: Artifact) -> None:
        man = artifact.manifest
        self.artifact = artifact
        self.d = man["target"]["hidden_size"]
        self.num_steps = man["target"]["num_steps"]
        self.tokens = list(man["target"]["tokens"])
        self.method = man["method"]
        self.default_alpha = float(man["alpha"])
        gate = man["gate"]
        self.calibration = gate["calibration"]
        self.aggregation = gate["aggregation"]
        self.threshold = float(gate["threshold"])
        # fires iff A·s + B < ln(1/t − 1)   (§6.2)
        self.platt_bound = math.log(1.0 / self.threshold - 1.0)
        self._steps: list[_Step | None] = [None] * self.num_steps

    def _step(self, m: int) -> _Step:
        st = self._steps[m]
        if st is None:
            a, p = self.artifact, f"steps.{m}."
            st = _Step()
            st.w = a.f64(p + "gate.weight")
            st.b = float(a.f64(p + "gate.bias")[0])
            if self.calibration == "platt":
                ab = a.f64(p + "gate.platt")
                st.A, st.B = float(ab[0]), float(ab[1])
            if self.method == "dimas":
                st.source = a.f64(p + "source")
                st.image = a.f32(p + "image")
            elif self.method == "mean-difference":
                st.shift = a.f64(p + "shift")
            else:
                st.rw = a.f64(p + "regression.weight")
                st.rb = float(a.f64(p + "regression.bias")[0])
                st.rt = float(a.f64(p + "regression.target")[0])
                st.rnorm2 = float(np.dot(st.rw, st.rw))
            self._steps[m] = st
        return st

    # ---------------------------------------------------------------- gate (§6.2)

    def gate_value(self, st: _Step, h: np.ndarray) -> float:
        """The quantity compared against the decision bound: s (none) or A·s + B (platt)."""
        s = float(np.dot(st.w, h)) + st.b
        if self.calibration == "platt":
            return st.A * s + st.B
        return s

    def fires(self, st: _Step, h: np.ndarray) -> bool:
        v = self.gate_value(st, h)
        if self.calibration == "platt":
            return v < self.platt_bound
        return v > 0.0

    # ---------------------------------------------------------------- checks (§6.1)

    def check_call(self, step, hidden, n_tokens, alpha) -> tuple[float, np.ndarray]:
        H = block_arg(hidden)  # a type error, before the §6.1 checks (as the native binding)
        if alpha is None:
            alpha = self.default_alpha
        if (
            isinstance(alpha, bool)
            or not isinstance(alpha, numbers.Real)
            or not math.isfinite(float(alpha))
            or not (0.0 <= float(alpha) <= 1.0)
        ):
            raise SteermapError(ErrorCode.INVALID_ALPHA, f"alpha {alpha!r} is not in [0, 1]")
        alpha = float(alpha)
        if not isinstance(step, numbers.Integral) or isinstance(step, bool) or not (0 <= step < self.num_steps):
            raise SteermapError(ErrorCode.STEP_OUT_OF_RANGE, f"step {step!r} is outside [0, {self.num_steps})")
        if (
            not isinstance(n_tokens, numbers.Integral)
            or isinstance(n_tokens, bool)
            or n_tokens < 0
            or H.size != int(n_tokens) * self.d
        ):
            raise SteermapError(
                ErrorCode.HIDDEN_SIZE_MISMATCH,
                f"block has {H.size} values, n_tokens x d = {n_tokens!r} x {self.d}",
            )
        n_tokens = int(n_tokens)
        if H.ndim != 1 and H.shape != (n_tokens, self.d):
            # one call: (n_tokens, d) or flat (the native binding also takes a (batch, n_tokens, d) batch)
            raise SteermapError(
                ErrorCode.HIDDEN_SIZE_MISMATCH,
                f"block has shape {H.shape}, expected (n_tokens, d) = ({n_tokens}, {self.d}) or flat",
            )
        if self.tokens[-1] >= n_tokens:
            raise SteermapError(
                ErrorCode.TOKEN_OUT_OF_RANGE, f"selected token {self.tokens[-1]} >= n_tokens {n_tokens}"
            )
        H = H.reshape(n_tokens, self.d)
        if not np.isfinite(H).all():
            raise SteermapError(ErrorCode.NON_FINITE_INPUT, "block holds NaN or Inf")
        return alpha, H

    # ---------------------------------------------------------------- apply (§6.3–§6.6)

    def steered_tokens(self, step: int, H: np.ndarray) -> list[int]:
        st = self._step(step)
        T = self.tokens
        if self.aggregation == "per-token":
            return [p for p in T if self.fires(st, H[p].astype(np.float64))]
        if self.aggregation == "majority":
            c = sum(1 for p in T if self.fires(st, H[p].astype(np.float64)))
            return list(T) if 2 * c > len(T) else []
        hbar = self.token_mean(H)
        return list(T) if self.fires(st, hbar) else []

    def token_mean(self, H: np.ndarray) -> np.ndarray:
        return H[self.tokens].astype(np.float64).sum(axis=0) / len(self.tokens)

    def nearest(self, st: _Step, h: np.ndarray) -> int:
        """argmin_i ‖h − X⁻_i‖², ties to the lowest index (exact brute force in f64)."""
        diff = st.source - h
        d2 = np.einsum("ij,ij->i", diff, diff)
        return int(np.argmin(d2))

    def apply(self, step: int, hidden, n_tokens: int, alpha: float | None = None) -> tuple[np.ndarray, list[int]]:
        """§6: returns (new float32 block shaped (n_tokens, d), steered positions)."""
        alpha, H = self.check_call(step, hidden, n_tokens, alpha)
        out = np.array(H, dtype=np.float32, copy=True)
        steered = self.steered_tokens(step, H)
        if not steered or alpha == 0.0:  # §6.5: α = 0 leaves the block bit-for-bit unchanged
            return out, steered
        st = self._step(step)
        if self.method == "dimas":
            for p in steered:
                h = H[p].astype(np.float64)
                y = st.image[self.nearest(st, h)]
                if alpha == 1.0:
                    out[p] = y  # §6.5: exactly y
                else:
                    out[p] = ((1.0 - alpha) * h + alpha * y.astype(np.float64)).astype(np.float32)
        elif self.method == "mean-difference":
            with np.errstate(over="ignore"):  # §6.8: an overflow to ±Inf is returned as computed
                for p in steered:
                    out[p] = (H[p].astype(np.float64) + alpha * st.shift).astype(np.float32)
        else:
            if self.aggregation == "token-mean":
                delta = self._regression_delta(st, self.token_mean(H))
            for p in steered:
                h = H[p].astype(np.float64)
                if self.aggregation != "token-mean":
                    delta = self._regression_delta(st, h)
                out[p] = (h + alpha * delta).astype(np.float32)
        return out, steered

    @staticmethod
    def _regression_delta(st: _Step, h: np.ndarray) -> np.ndarray:
        s_hat = float(np.dot(st.rw, h)) + st.rb
        return (st.rt - s_hat) * st.rw / st.rnorm2
