"""Exact F16/BF16 <-> f32 conversion (spec §4.2).

F16 uses numpy's float16. numpy has no bfloat16, so BF16 tensors are held as a
:class:`BF16Array` (the raw uint16 bit patterns) and converted by bit manipulation:
BF16 -> f32 is a 16-bit left shift (exact); f32 -> BF16 rounds to nearest, ties to even.
"""

from __future__ import annotations

import numpy as np


def bf16_bits_to_f32(bits: np.ndarray) -> np.ndarray:
    """Exact conversion of BF16 bit patterns (uint16) to float32."""
    b = np.asarray(bits, dtype=np.uint16)
    return (b.astype(np.uint32) << np.uint32(16)).view(np.float32)


def f32_to_bf16_bits(values: np.ndarray) -> np.ndarray:
    """float32 -> BF16 bit patterns with round-to-nearest-even (NaN stays a quiet NaN)."""
    x = np.ascontiguousarray(values, dtype=np.float32)
    u = x.view(np.uint32)
    lsb = (u >> np.uint32(16)) & np.uint32(1)
    rounded = ((u.astype(np.uint64) + np.uint64(0x7FFF) + lsb.astype(np.uint64)) >> np.uint64(16)).astype(np.uint16)
    nan = np.isnan(x)
    if nan.any():
        quiet = ((u >> np.uint32(16)) | np.uint32(0x0040)).astype(np.uint16)
        rounded = np.where(nan, quiet, rounded)
    return rounded.astype(np.uint16)


class BF16Array:
    """A BF16 tensor: raw bit patterns (``bits``, uint16, C-contiguous) plus shape."""

    __slots__ = ("bits",)

    def __init__(self, bits: np.ndarray) -> None:
        b = np.asarray(bits)
        if b.dtype != np.uint16:
            raise TypeError("BF16Array needs uint16 bit patterns; use BF16Array.from_float32")
        self.bits = np.ascontiguousarray(b)

    @classmethod
    def from_float32(cls, values) -> BF16Array:
        """Round float values to BF16 (nearest, ties to even)."""
        return cls(f32_to_bf16_bits(np.asarray(values, dtype=np.float32)))

    def to_float32(self) -> np.ndarray:
        return bf16_bits_to_f32(self.bits)

    @property
    def shape(self) -> tuple[int, ...]:
        return self.bits.shape

    @property
    def size(self) -> int:
        return int(self.bits.size)

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, BF16Array)
            and self.bits.shape == other.bits.shape
            and bool(np.array_equal(self.bits, other.bits))
        )

    def __repr__(self) -> str:
        return f"BF16Array(shape={self.shape})"


def to_half(values, dtype: str):
    """Convert float values to a half-precision tensor: ``dtype`` is ``"f16"`` or ``"bf16"``."""
    if dtype == "f16":
        return np.ascontiguousarray(np.asarray(values, dtype=np.float32).astype(np.float16))
    if dtype == "bf16":
        return BF16Array.from_float32(values)
    if dtype == "f32":
        return np.ascontiguousarray(values, dtype=np.float32)
    raise ValueError(f"unknown half dtype {dtype!r}")
