"""The in-memory artifact: a manifest dict plus named tensors."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .halfprec import BF16Array

#: numpy dtype -> spec dtype, for tensors held as numpy arrays.
NUMPY_TO_SPEC: dict[np.dtype, str] = {
    np.dtype(np.bool_): "BOOL",
    np.dtype(np.uint8): "U8",
    np.dtype(np.int8): "I8",
    np.dtype(np.uint16): "U16",
    np.dtype(np.int16): "I16",
    np.dtype(np.float16): "F16",
    np.dtype(np.uint32): "U32",
    np.dtype(np.int32): "I32",
    np.dtype(np.float32): "F32",
    np.dtype(np.uint64): "U64",
    np.dtype(np.int64): "I64",
    np.dtype(np.float64): "F64",
}

TensorValue = np.ndarray | BF16Array


def spec_dtype(value: TensorValue) -> str:
    """The spec dtype string (§2.2.5) a tensor value is stored as."""
    if isinstance(value, BF16Array):
        return "BF16"
    dt = np.asarray(value).dtype.newbyteorder("=")
    try:
        return NUMPY_TO_SPEC[dt]
    except KeyError:
        raise TypeError(f"numpy dtype {value.dtype} has no steermap dtype") from None


@dataclass
class Artifact:
    """A steering artifact.

    ``manifest`` is the parsed manifest object (§3). ``tensors`` maps names (§4.1) to numpy
    arrays whose dtype is the stored dtype (float32 -> F32, float16 -> F16, int64 -> I64, ...)
    or to :class:`BF16Array` for BF16. Tensors returned by ``decode`` are read-only views.
    """

    manifest: dict
    tensors: dict[str, TensorValue] = field(default_factory=dict)

    def dtype(self, name: str) -> str:
        return spec_dtype(self.tensors[name])

    def f32(self, name: str) -> np.ndarray:
        """A tensor converted to float32 (exact for F16/BF16)."""
        v = self.tensors[name]
        if isinstance(v, BF16Array):
            return v.to_float32()
        return np.asarray(v).astype(np.float32, copy=False)

    def f64(self, name: str) -> np.ndarray:
        return self.f32(name).astype(np.float64)

    @property
    def hidden_size(self) -> int:
        return self.manifest["target"]["hidden_size"]

    @property
    def num_steps(self) -> int:
        return self.manifest["target"]["num_steps"]

    @property
    def tokens(self) -> list[int]:
        return list(self.manifest["target"]["tokens"])

    @property
    def method(self) -> str:
        return self.manifest["method"]

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Artifact):
            return NotImplemented
        if self.manifest != other.manifest or self.tensors.keys() != other.tensors.keys():
            return False
        for k, a in self.tensors.items():
            b = other.tensors[k]
            if isinstance(a, BF16Array) or isinstance(b, BF16Array):
                if a != b:
                    return False
                continue
            a, b = np.asarray(a), np.asarray(b)
            if spec_dtype(a) != spec_dtype(b) or a.shape != b.shape:
                return False
            if a.tobytes() != b.tobytes():
                return False
        return True
