"""The safetensors container (spec §2): a hand-written reader that performs the §2.2
structural checks in order, and a writer built on the ``safetensors`` library.

Nothing sized by the header is allocated before all §2.2 checks have passed (§2.3).
"""

from __future__ import annotations

import json
import math
import re
import struct
from dataclasses import dataclass

import numpy as np
from safetensors import TensorSpec, serialize

from .errors import ErrorCode, SteermapError
from .limits import Limits

#: dtype string -> element size in bytes (§2.2.5).
DTYPE_SIZES: dict[str, int] = {
    "BOOL": 1,
    "U8": 1,
    "I8": 1,
    "U16": 2,
    "I16": 2,
    "F16": 2,
    "BF16": 2,
    "U32": 4,
    "I32": 4,
    "F32": 4,
    "U64": 8,
    "I64": 8,
    "F64": 8,
}

#: spec dtype -> little-endian numpy dtype used to view the bytes (BF16 is viewed as raw uint16).
NUMPY_DTYPES: dict[str, str] = {
    "BOOL": "|b1",
    "U8": "|u1",
    "I8": "|i1",
    "U16": "<u2",
    "I16": "<i2",
    "F16": "<f2",
    "BF16": "<u2",
    "U32": "<u4",
    "I32": "<i4",
    "F32": "<f4",
    "U64": "<u8",
    "I64": "<i8",
    "F64": "<f8",
}

#: spec dtype -> the ``safetensors`` library's dtype name (writer).
_LIB_DTYPES: dict[str, str] = {
    "BOOL": "bool",
    "U8": "uint8",
    "I8": "int8",
    "U16": "uint16",
    "I16": "int16",
    "F16": "float16",
    "BF16": "bfloat16",
    "U32": "uint32",
    "I32": "int32",
    "F32": "float32",
    "U64": "uint64",
    "I64": "int64",
    "F64": "float64",
}

U64_LIMIT = 1 << 64


@dataclass(frozen=True, slots=True)
class TensorInfo:
    """One header entry after §2.2 validation; ``begin``/``end`` are relative to the buffer."""

    name: str
    dtype: str
    shape: tuple[int, ...]
    begin: int
    end: int


@dataclass(frozen=True)
class Container:
    """A structurally valid safetensors file."""

    data: bytes | bytearray | memoryview
    header_len: int
    metadata: dict[str, str] | None
    tensors: dict[str, TensorInfo]

    @property
    def buffer_start(self) -> int:
        return 8 + self.header_len

    def raw(self, name: str) -> memoryview:
        info = self.tensors[name]
        start = self.buffer_start
        return memoryview(self.data)[start + info.begin : start + info.end]

    def array(self, name: str) -> np.ndarray:
        """The tensor as a read-only little-endian numpy view (BF16 as uint16 bits)."""
        info = self.tensors[name]
        dtype = np.dtype(NUMPY_DTYPES[info.dtype])
        if info.end == info.begin:
            arr = np.frombuffer(self.raw(name), dtype=dtype)
        else:  # no memoryview slice per tensor (~250 k of them in a hostile header)
            count = (info.end - info.begin) // dtype.itemsize
            arr = np.frombuffer(self.data, dtype=dtype, count=count, offset=self.buffer_start + info.begin)
        return arr.reshape(info.shape)


class _Reject(ValueError):
    """Raised inside JSON hooks for constructs that are not strict JSON."""


def _reject_constant(name: str):
    raise _Reject(f"{name} is not JSON")


def _parse_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise _Reject(f"number {text} overflows binary64")
    return value


class NegativeZero(float):
    """The value of a ``-0`` literal: the binary64 -0.0 (§2.4: not an integer literal), a float
    in every computation (and in JSON output), that shows as the file wrote it: ``-0``."""

    __slots__ = ()

    def __new__(cls, _value: float = -0.0):  # the argument: for copy and pickle
        return super().__new__(cls, -0.0)

    def __repr__(self) -> str:
        return "-0"

    __str__ = __repr__


def _parse_int(text: str) -> int | float:
    if text == "-0":
        return NegativeZero()  # §2.4: `-0` is not an integer literal (the binary64 -0.0, as safetensors reads it)
    value = int(text)
    if abs(value) >= U64_LIMIT:
        try:
            float(value)
        except OverflowError:
            raise _Reject(f"number {text[:20]}... overflows binary64") from None
    return value


def _no_duplicates(pairs: list) -> dict:
    """``object_pairs_hook``: reject an object with two members of the same name (§2.4.5)."""
    out = dict(pairs)
    if len(out) != len(pairs):
        seen = set()
        for k, _ in pairs:
            if k in seen:
                raise _Reject(f"duplicate key {k[:40]!r}")
            seen.add(k)
    return out


def strict_json_loads(text: str):
    """Strict JSON (§2.4): RFC 8259 only, no number beyond binary64, no lone surrogate, depth <= 64,
    no duplicate keys.

    Duplicates are rejected while parsing, so no value is ever overwritten and the surrogate and
    depth checks that follow see every value of the text (the same decision as checking them all
    during parsing). ``-0`` parses as -0.0 (a :class:`NegativeZero`). Raises ``ValueError`` (incl.
    ``json.JSONDecodeError``) on any violation.
    """
    value = json.loads(
        text,
        parse_constant=_reject_constant,
        parse_float=_parse_float,
        parse_int=_parse_int,
        object_pairs_hook=_no_duplicates,
    )
    # Both walks visit every value, which for a header of ~250 k tensors costs seconds and a
    # stack as large as the tree; the text decides cheaply when they cannot fail (same answer).
    if _MAY_HOLD_SURROGATE.search(text):
        _check_strings(value)
    if isinstance(value, (dict, list)) and _max_nesting(text) > MAX_JSON_DEPTH:
        _check_depth(value)
    return value


#: a ``\uD800``-``\uDFFF`` escape; valid UTF-8 text cannot hold a surrogate any other way. A match
#: preceded by an escaped backslash (``\\uD800``, no surrogate) only costs the full walk.
_MAY_HOLD_SURROGATE = re.compile(r"\\u[dD][89abcdefABCDEF]")
_JSON_STRING = re.compile(r'"(?:[^"\\]|\\.)*"')


def _max_nesting(text: str) -> int:
    """The deepest nesting of objects/arrays in valid JSON ``text`` (brackets inside strings
    excluded): the depth ``_check_depth`` measures, from the text, in linear time."""
    if text.count("{") + text.count("[") <= MAX_JSON_DEPTH:
        return 0  # cannot nest deeper than the limit (the caller only compares with it)
    if "\\" in text:
        b = np.frombuffer(_JSON_STRING.sub("", text).encode("ascii", "ignore"), np.uint8)
    else:  # no escapes: a quote always opens or closes a string
        b = np.frombuffer(text.encode("utf-8"), np.uint8)
        inside = np.bitwise_xor.accumulate((b == 0x22).view(np.uint8))
        b = b[inside == 0]
    b = b[(b == 0x5B) | (b == 0x5D) | (b == 0x7B) | (b == 0x7D)]
    if b.size == 0:
        return 0
    steps = np.where((b == 0x5B) | (b == 0x7B), 1, -1).astype(np.int32)
    return int(np.cumsum(steps).max())


MAX_JSON_DEPTH = 64  # §2.2.4 / §3.1: objects and arrays nested deeper are rejected


def _check_depth(value) -> None:
    """Reject JSON nested more than MAX_JSON_DEPTH levels (the outermost value is level 1)."""
    stack = [(value, 1)]
    while stack:
        v, depth = stack.pop()
        if isinstance(v, (dict, list)):
            if depth > MAX_JSON_DEPTH:
                raise _Reject(f"JSON nested deeper than {MAX_JSON_DEPTH} levels")
            children = v.values() if isinstance(v, dict) else v
            stack.extend((x, depth + 1) for x in children)


def _check_strings(value) -> None:
    """Reject strings holding lone UTF-16 surrogates (escapes like ``\\ud800``)."""
    stack = [value]
    while stack:
        v = stack.pop()
        if isinstance(v, str):
            try:
                v.encode("utf-8")
            except UnicodeEncodeError:
                raise _Reject("string holds a lone surrogate") from None
        elif isinstance(v, dict):
            for k, x in v.items():
                stack.append(k)
                stack.append(x)
        elif isinstance(v, list):
            stack.extend(v)


def _is_u64(v) -> bool:
    return type(v) is int and 0 <= v < U64_LIMIT


def _header_error(msg: str) -> SteermapError:
    return SteermapError(ErrorCode.INVALID_HEADER, msg)


def parse_container(data: bytes | bytearray | memoryview, limits: Limits = Limits()) -> Container:
    """Run the §2.2 checks in order and return the parsed container."""
    length = len(data)
    # §2.2.1
    if length < 8:
        raise SteermapError(ErrorCode.TRUNCATED, f"file is {length} bytes, shorter than 8")
    (n,) = struct.unpack("<Q", bytes(data[:8]))
    # §2.2.2
    if n > limits.max_header_bytes:
        raise SteermapError(
            ErrorCode.LIMIT_EXCEEDED,
            f"header length {n} exceeds max_header_bytes {limits.max_header_bytes}",
        )
    # §2.2.3
    if 8 + n > length:
        raise SteermapError(ErrorCode.TRUNCATED, f"header length {n} runs past the end of a {length}-byte file")
    # §2.2.4
    raw = bytes(data[8 : 8 + n])
    try:
        text = raw.decode("utf-8", errors="strict")
    except UnicodeDecodeError as e:
        raise _header_error(f"header is not valid UTF-8 ({e.reason} at byte {e.start})") from None
    if not raw.startswith(b"{"):
        raise _header_error("header does not start with '{'")
    try:
        header = strict_json_loads(text)
    except (ValueError, RecursionError) as e:
        raise _header_error(f"header is not JSON: {e}") from None
    if not isinstance(header, dict):
        raise _header_error("header is not a JSON object")
    # §2.2.5
    metadata = None
    if "__metadata__" in header:
        md = header["__metadata__"]
        if not isinstance(md, dict) or not all(isinstance(v, str) for v in md.values()):
            raise _header_error("__metadata__ is not an object of strings")
        metadata = md
    infos: dict[str, TensorInfo] = {}
    # Each entry is dropped from the parsed header once converted, so the tree and the
    # TensorInfo table are not both held in full (a header of ~250 k tiny tensors).
    for name in list(header):
        if name == "__metadata__":
            continue
        entry = header.pop(name)
        if not isinstance(entry, dict):
            raise _header_error(f"tensor {name!r}: entry is not an object")
        dtype = entry.get("dtype")
        if not isinstance(dtype, str) or dtype not in DTYPE_SIZES:
            raise _header_error(f"tensor {name!r}: missing or unknown dtype {dtype!r}")
        shape = entry.get("shape")
        if not isinstance(shape, list) or not all(_is_u64(s) for s in shape):
            raise _header_error(f"tensor {name!r}: shape is not an array of non-negative integers")
        offs = entry.get("data_offsets")
        if not isinstance(offs, list) or len(offs) != 2 or not all(_is_u64(o) for o in offs) or offs[0] > offs[1]:
            raise _header_error(f"tensor {name!r}: data_offsets is not [begin, end] with begin <= end")
        infos[name] = TensorInfo(name, dtype, tuple(shape), offs[0], offs[1])
    # §2.2.6 (ties in begin are taken shortest first, i.e. ordered by (begin, end))
    buffer_len = length - 8 - n
    expected = 0
    for info in sorted(infos.values(), key=lambda t: (t.begin, t.end)):
        if info.begin != expected:
            kind = "gap" if info.begin > expected else "overlap"
            raise SteermapError(
                ErrorCode.INVALID_OFFSETS,
                f"tensor {info.name!r} starts at {info.begin}, expected {expected} ({kind})",
            )
        count = 1
        for s in info.shape:
            count *= s
            if count >= U64_LIMIT:
                break
        nbytes = count * DTYPE_SIZES[info.dtype]
        if count >= U64_LIMIT or nbytes >= U64_LIMIT:
            raise SteermapError(ErrorCode.INVALID_OFFSETS, f"tensor {info.name!r}: size overflows")
        if info.end - info.begin != nbytes:
            raise SteermapError(
                ErrorCode.INVALID_OFFSETS,
                f"tensor {info.name!r}: {info.end - info.begin} bytes, shape x dtype needs {nbytes}",
            )
        expected = info.end
    if expected != buffer_len:
        raise SteermapError(ErrorCode.INVALID_OFFSETS, f"tensors end at {expected}, buffer is {buffer_len} bytes")
    return Container(data, n, metadata, infos)


def write_container(
    tensors: dict[str, tuple[str, tuple[int, ...], np.ndarray]], metadata: dict[str, str] | None
) -> bytes:
    """Serialise with the safetensors library.

    ``tensors`` maps name -> (spec dtype, shape, C-contiguous little-endian numpy array of the
    raw element bytes). Does no spec validation (the conformance generator writes bad files too).
    """
    keep = []
    specs = {}
    for name, (dtype, shape, arr) in tensors.items():
        a = np.ascontiguousarray(arr)
        if a.dtype.byteorder == ">":
            a = a.astype(a.dtype.newbyteorder("<"))
        keep.append(a)
        specs[name] = TensorSpec(dtype=_LIB_DTYPES[dtype], shape=list(shape), data_ptr=a.ctypes.data, data_len=a.nbytes)
    out = bytes(serialize(specs, metadata=metadata))
    del keep
    return out


def build_raw(header: dict | str | bytes, buffer: bytes = b"", header_len: int | None = None) -> bytes:
    """Assemble a file from an arbitrary header (object, text or bytes) and buffer.

    ``header_len`` overrides the length field (for malformed files). Used by the generator.
    """
    if isinstance(header, dict):
        hb = json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode("utf-8")
    elif isinstance(header, str):
        hb = header.encode("utf-8")
    else:
        hb = bytes(header)
    n = len(hb) if header_len is None else header_len
    return struct.pack("<Q", n) + hb + buffer
