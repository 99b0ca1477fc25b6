"""Error catalogue of spec §8: every failure is a :class:`SteermapError` with a stable code."""

from __future__ import annotations


class ErrorCode:
    """The stable snake_case error codes of spec §8."""

    IO = "io"
    TRUNCATED = "truncated"
    LIMIT_EXCEEDED = "limit_exceeded"
    INVALID_HEADER = "invalid_header"
    INVALID_OFFSETS = "invalid_offsets"
    MISSING_MANIFEST = "missing_manifest"
    INVALID_MANIFEST = "invalid_manifest"
    UNSUPPORTED_FORMAT = "unsupported_format"
    UNSUPPORTED_VERSION = "unsupported_version"
    UNSUPPORTED_FEATURE = "unsupported_feature"
    INVALID_VALUE = "invalid_value"
    MISSING_TENSOR = "missing_tensor"
    DTYPE_MISMATCH = "dtype_mismatch"
    SHAPE_MISMATCH = "shape_mismatch"
    NON_FINITE = "non_finite"
    IMAGE_MISMATCH = "image_mismatch"
    INVALID_ALPHA = "invalid_alpha"
    STEP_OUT_OF_RANGE = "step_out_of_range"
    HIDDEN_SIZE_MISMATCH = "hidden_size_mismatch"
    TOKEN_OUT_OF_RANGE = "token_out_of_range"
    NON_FINITE_INPUT = "non_finite_input"

    ALL: frozenset[str] = frozenset()  # filled below


ErrorCode.ALL = frozenset(v for k, v in vars(ErrorCode).items() if k.isupper() and isinstance(v, str))

#: Codes raised while loading an artifact (§2–§4).
LOAD_CODES = ErrorCode.ALL - {
    ErrorCode.IO,
    ErrorCode.INVALID_ALPHA,
    ErrorCode.STEP_OUT_OF_RANGE,
    ErrorCode.HIDDEN_SIZE_MISMATCH,
    ErrorCode.TOKEN_OUT_OF_RANGE,
    ErrorCode.NON_FINITE_INPUT,
}

#: Codes raised by ``apply`` (§6.1).
APPLY_CODES = frozenset(
    {
        ErrorCode.INVALID_ALPHA,
        ErrorCode.STEP_OUT_OF_RANGE,
        ErrorCode.HIDDEN_SIZE_MISMATCH,
        ErrorCode.TOKEN_OUT_OF_RANGE,
        ErrorCode.NON_FINITE_INPUT,
    }
)


class SteermapError(Exception):
    """A failure with a stable spec §8 ``code`` and a human-readable ``message``."""

    def __init__(self, code: str, message: str = "") -> None:
        if code not in ErrorCode.ALL:
            raise ValueError(f"unknown steermap error code {code!r}")
        self.code = code
        self.message = message
        super().__init__(f"{code}: {message}" if message else code)

    def __repr__(self) -> str:
        return f"SteermapError({self.code!r}, {self.message!r})"
