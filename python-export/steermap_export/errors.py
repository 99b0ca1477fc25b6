"""Errors raised by the steermap exporter (fitting, inputs, legacy conversion).

Every error carries a stable snake_case ``code`` so that scripts and tests can
match on it; the message says what was wrong and how to fix it. Errors about
the artifact format itself come from :mod:`steermap_export.reference`
(``SteermapError``, the codes of spec §8). The two sets of codes are disjoint:
an exporter code never reuses a spec code with another meaning (problems with
the *inputs* of a fit are ``input_*``).

``str(ExportError)`` is ``"<code>: <message>"``, like ``str(SteermapError)``; the
command line prints ``error[<code>]: <message>`` for both and exits 1.
"""

from __future__ import annotations

__all__ = ["ExportError", "EXPORT_ERROR_CODES"]

#: code -> meaning. Stable: tests and tools match on these strings.
EXPORT_ERROR_CODES = {
    "input_io": "an input/output file could not be read or written",
    "invalid_input": "the input data is malformed (missing key, wrong dtype, inconsistent labels)",
    "input_shape": "input arrays disagree in shape (rows, hidden size, action width)",
    "step_mismatch": "flow-matching steps are missing, not contiguous, or a requested step is absent",
    "input_non_finite": "NaN or Inf in activations, actions or feature values",
    "too_few_samples": "a tail (or the training set) has fewer samples than required",
    "single_class": "the gate training set has only one class",
    "unknown_feature": "the feature name is not known",
    "unknown_solver": "the transport solver name is not known",
    "unknown_method": "the steering method name is not known",
    "unknown_split": "the split/generalisation setting is not known or its arguments are invalid",
    "invalid_argument": "an option is outside its allowed range",
    "solver_failed": "the transport solver failed or returned an unusable plan",
    "legacy_format": "the legacy DiMaS file does not have the expected layout",
    "unsafe_pickle": "the legacy file references a class outside the unpickling allow-list",
    "missing_dependency": "an optional dependency (e.g. torch) is needed but not installed",
}


class ExportError(ValueError):
    """A bad input or option, detected before (or instead of) long computation."""

    def __init__(self, code: str, message: str):
        if code not in EXPORT_ERROR_CODES:  # pragma: no cover - programming error
            raise AssertionError(f"unknown export error code {code!r}")
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message

    def __repr__(self) -> str:
        return f"ExportError({self.code!r}, {self.message!r})"

    def __reduce__(self):
        # pickled across worker processes (parallel steps, sweeps): rebuild from code + message
        return (type(self), (self.code, self.message))
