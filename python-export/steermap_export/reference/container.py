"""The safetensors container (spec §2): a hand-written reader that performs the §2.2
structural checks in order, and a writer built on the ``safetensors`` library.

Nothing sized by the header is allocated before all §2.2 checks have passed (§2.3).
"""

from __future__ import annotations

import array
import bisect
import json
import math
import re
import reprlib
import struct
from collections.abc import Mapping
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


_DTYPE_NAMES = tuple(DTYPE_SIZES)
_DTYPE_CODES = {name: i for i, name in enumerate(_DTYPE_NAMES)}


class TensorTable(Mapping):
    """The header's tensor entries, name -> :class:`TensorInfo`, held compactly.

    A 16 MiB header holds ~250 k tiny entries; one Python object per field of each would cost
    ~1 kB per entry (§7: memory linear in the file with a small constant). Here an entry is its
    name (one string in a list) plus one row of flat arrays; lookups go through the names
    sorted once (no dict of ~250 k entries); :class:`TensorInfo` is built on access.
    """

    def __init__(self) -> None:
        self._names: list[str] = []
        self._dtype = bytearray()
        self._begin = array.array("Q")  # 8 bytes per value while growing; numpy views by _freeze()
        self._end = array.array("Q")
        self._rank = array.array("q")
        self._dims = array.array("Q")
        self._sorted: list[str] = []
        self._order = np.zeros(0, dtype=np.int64)
        self._dim_start = np.zeros(1, dtype=np.int64)

    def _add(self, name: str, dtype: str, shape: list[int], begin: int, end: int) -> None:
        self._names.append(name)
        self._dtype.append(_DTYPE_CODES[dtype])
        self._begin.append(begin)
        self._end.append(end)
        self._rank.append(len(shape))
        self._dims.extend(shape)

    def _freeze(self) -> str | None:
        """Pack the arrays and index the names; returns a name that occurs twice, if any."""
        self._order = np.argsort(np.array(self._names, dtype=object), kind="stable")
        self._sorted = [self._names[i] for i in self._order]
        duplicate = next((a for a, b in zip(self._sorted, self._sorted[1:]) if a == b), None)
        self._begin = np.frombuffer(self._begin, dtype=np.uint64)
        self._end = np.frombuffer(self._end, dtype=np.uint64)
        self._dim_start = np.concatenate(([0], np.cumsum(np.frombuffer(self._rank, dtype=np.int64))))
        self._rank = None
        self._dims = np.frombuffer(self._dims, dtype=np.uint64)
        return duplicate

    def _find(self, name: object) -> int:
        """Entry number of ``name``, or -1."""
        if not isinstance(name, str):
            return -1
        pos = bisect.bisect_left(self._sorted, name)
        if pos < len(self._sorted) and self._sorted[pos] == name:
            return int(self._order[pos])
        return -1

    def _entry(self, name: str) -> int:
        i = self._find(name)
        if i < 0:
            raise KeyError(name)
        return i

    def __getitem__(self, name: str) -> TensorInfo:
        i = self._entry(name)
        return TensorInfo(name, _DTYPE_NAMES[self._dtype[i]], self._shape(i), int(self._begin[i]), int(self._end[i]))

    def __contains__(self, name: object) -> bool:
        return self._find(name) >= 0

    def __iter__(self):
        return iter(self._names)

    def __len__(self) -> int:
        return len(self._names)

    def _shape(self, i: int) -> tuple[int, ...]:
        return tuple(int(x) for x in self._dims[int(self._dim_start[i]) : int(self._dim_start[i + 1])])

    def dtype(self, name: str) -> str:
        return _DTYPE_NAMES[self._dtype[self._entry(name)]]

    def shape(self, name: str) -> tuple[int, ...]:
        return self._shape(self._entry(name))

    def by_offset(self):
        """``TensorInfo`` of every entry, ordered by (begin, end) (§2.2.6)."""
        for i in np.lexsort((self._end, self._begin)):
            i = int(i)
            name = self._names[i]
            yield TensorInfo(name, _DTYPE_NAMES[self._dtype[i]], self._shape(i), int(self._begin[i]), int(self._end[i]))


class _View(Mapping):
    """A read-only ``name -> field`` view of a :class:`TensorTable` (dtype or shape)."""

    def __init__(self, table: TensorTable, field) -> None:
        self._table, self._field = table, field

    def __getitem__(self, name: str):
        if name not in self._table:
            raise KeyError(name)
        return self._field(name)

    def __iter__(self):
        return iter(self._table)

    def __len__(self) -> int:
        return len(self._table)


@dataclass(frozen=True)
class Container:
    """A structurally valid safetensors file."""

    data: bytes | bytearray | memoryview
    header_len: int
    metadata: dict[str, str] | None
    tensors: TensorTable

    @property
    def dtypes(self) -> Mapping:
        """``name -> dtype`` for every entry, without building one dict per field."""
        return _View(self.tensors, self.tensors.dtype)

    @property
    def shapes(self) -> Mapping:
        return _View(self.tensors, self.tensors.shape)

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


_STRICT = json.JSONDecoder(
    parse_constant=_reject_constant,
    parse_float=_parse_float,
    parse_int=_parse_int,
    object_pairs_hook=_no_duplicates,
)
_WS = re.compile(r"[ \t\n\r]*")


def strict_json_loads(text: str):
    """Strict JSON (§2.4): RFC 8259 only, no number beyond binary64, no lone surrogate, depth <= 64,
    no duplicate keys.

    Duplicates are rejected while parsing, so no value is ever overwritten and the surrogate and
    depth checks that follow see every value of the text (the same decision as checking them all
    during parsing). ``-0`` parses as -0.0 (a :class:`NegativeZero`). Raises ``ValueError`` (incl.
    ``json.JSONDecodeError``) on any violation.
    """
    value = _STRICT.decode(text)
    # Both walks visit every value, which for a header of ~250 k tensors costs seconds and a
    # stack as large as the tree; the text decides cheaply when they cannot fail (same answer).
    if _MAY_HOLD_SURROGATE.search(text):
        _check_strings(value)
    if isinstance(value, (dict, list)) and _max_nesting(text) > MAX_JSON_DEPTH:
        _check_depth(value)
    return value


def strict_json_members(text: str):
    """The members ``(name, value)`` of the JSON object ``text``, in order, each value parsed and
    checked by the rules of :func:`strict_json_loads` on its own.

    The same decision as ``strict_json_loads(text).items()`` (duplicate names at the top level
    are the caller's to detect: it sees every name), but the object is never held as one tree:
    a 16 MiB header of ~250 k tensor entries would cost ~1 kB per entry as dicts (§7).
    """
    surrogates = _MAY_HOLD_SURROGATE.search(text) is not None
    deep = _max_nesting(text) > MAX_JSON_DEPTH
    scan = _STRICT.scan_once
    i = _WS.match(text, 0).end()
    if text[i : i + 1] != "{":
        raise _Reject("not a JSON object")
    i = _WS.match(text, i + 1).end()
    if text[i : i + 1] == "}":
        i += 1
    else:
        while True:
            if text[i : i + 1] != '"':
                raise _Reject(f"expected a member name at character {i}")
            name, i = json.decoder.scanstring(text, i + 1, True)
            i = _WS.match(text, i).end()
            if text[i : i + 1] != ":":
                raise _Reject(f"expected ':' at character {i}")
            i = _WS.match(text, i + 1).end()
            try:
                value, i = scan(text, i)
            except StopIteration as e:
                raise _Reject(f"expected a value at character {e.value}") from None
            if surrogates:
                _check_strings([name, value])
            if deep:
                _check_depth(value, 2)
            yield name, value
            i = _WS.match(text, i).end()
            c = text[i : i + 1]
            if c == ",":
                i = _WS.match(text, i + 1).end()
            elif c == "}":
                i += 1
                break
            else:
                raise _Reject(f"expected ',' or '}}' at character {i}")
    if _WS.match(text, i).end() != len(text):
        raise _Reject("trailing characters after the JSON value")


#: a ``\uD800``-``\uDFFF`` escape; valid UTF-8 text cannot hold a surrogate any other way. A match
#: preceded by an escaped backslash (``\\uD800``, no surrogate) only costs the full walk.
_MAY_HOLD_SURROGATE = re.compile(r"\\u[dD][89abcdefABCDEF]")


def _max_nesting(text: str) -> int:
    """The deepest nesting of objects/arrays in valid JSON ``text`` (brackets inside strings
    excluded): the depth ``_check_depth`` measures, from the text, in linear time, chunk by
    chunk (a small constant of memory beside the text, §7).

    A quote opens or closes a string unless an odd number of backslashes precede it (outside
    strings JSON has no backslash); the backslash run and the inside-a-string parity carry over
    from one chunk to the next. UTF-8 continuation bytes never equal these ASCII bytes.
    """
    if text.count("{") + text.count("[") <= MAX_JSON_DEPTH:
        return 0  # cannot nest deeper than the limit (the caller only compares with it)
    deepest = level = 0
    inside = 0  # 1 while inside a string at the chunk boundary
    run = 0  # backslashes immediately before the chunk
    for start in range(0, len(text), _NESTING_CHUNK):
        b = np.frombuffer(text[start : start + _NESTING_CHUNK].encode("utf-8"), np.uint8)
        pos = np.arange(b.size, dtype=np.int64)
        last_plain = np.maximum.accumulate(np.where(b == 0x5C, -1 - run, pos))
        before = np.concatenate(([-1 - run], last_plain[:-1]))
        quote = (b == 0x22) & (((pos - 1 - before) & 1) == 0)
        parity = np.bitwise_xor.accumulate(quote.view(np.uint8)) ^ inside
        inside = int(parity[-1])
        run = int(b.size - 1 - last_plain[-1])
        b = b[parity == 0]
        b = b[(b == 0x5B) | (b == 0x5D) | (b == 0x7B) | (b == 0x7D)]
        if b.size == 0:
            continue
        depth = np.cumsum(np.where((b == 0x5B) | (b == 0x7B), 1, -1).astype(np.int32)) + level
        deepest = max(deepest, int(depth.max()))
        level = int(depth[-1])
    return deepest


_NESTING_CHUNK = 1 << 16


MAX_JSON_DEPTH = 64  # §2.2.4 / §3.1: objects and arrays nested deeper are rejected


def _check_depth(value, level: int = 1) -> None:
    """Reject JSON nested more than MAX_JSON_DEPTH levels (the outermost value is level 1;
    ``value`` sits at ``level``)."""
    stack = [(value, level)]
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


def _short(value) -> str:
    """``repr`` cut to 60 characters (a message never carries a whole hostile value)."""
    text = reprlib.repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _entry_fields(name: str, entry) -> tuple[str, list[int], int, int]:
    """§2.2.5 for one tensor entry: (dtype, shape, begin, end); members other than these three
    are ignored (§2.2.5)."""
    if not isinstance(entry, dict):
        raise _header_error(f"tensor {name!r}: entry is not an object")
    dtype = entry.get("dtype")
    if not isinstance(dtype, str) or dtype not in DTYPE_SIZES:
        raise _header_error(f"tensor {name!r}: missing or unknown dtype {dtype!r}")
    shape = entry.get("shape")
    if not isinstance(shape, list):
        raise _header_error(f"tensor {name!r}: shape is not an array")
    for i, dim in enumerate(shape):
        if not _is_u64(dim):
            raise _header_error(
                f"tensor {name!r}: shape[{i}] must be a non-negative integer literal, got {_short(dim)}"
            )
    offs = entry.get("data_offsets")
    if not isinstance(offs, list) or len(offs) != 2 or not all(_is_u64(o) for o in offs) or offs[0] > offs[1]:
        raise _header_error(f"tensor {name!r}: data_offsets is not [begin, end] with begin <= end, got {_short(offs)}")
    return dtype, shape, offs[0], offs[1]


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
    # §2.2.4 (UTF-8, '{', strict JSON) and §2.2.5 (entries), one member at a time
    raw = memoryview(data)[8 : 8 + n]
    try:
        text = str(raw, "utf-8", "strict")
    except UnicodeDecodeError as e:
        raise _header_error(f"header is not valid UTF-8 ({e.reason} at byte {e.start})") from None
    finally:
        raw.release()
    if not text.startswith("{"):
        raise _header_error("header does not start with '{'")
    metadata = None
    seen_metadata = False
    infos = TensorTable()
    try:
        for name, entry in strict_json_members(text):
            if name == "__metadata__":
                if seen_metadata:
                    raise _Reject("duplicate key '__metadata__'")
                seen_metadata = True
                if not isinstance(entry, dict) or not all(isinstance(v, str) for v in entry.values()):
                    raise _header_error("__metadata__ is not an object of strings")
                metadata = entry
                continue
            infos._add(name, *_entry_fields(name, entry))
    except (ValueError, RecursionError) as e:
        raise _header_error(f"header is not JSON: {e}") from None
    del text
    duplicate = infos._freeze()
    if duplicate is not None:
        raise _header_error(f"header is not JSON: duplicate key {duplicate[:40]!r}")
    # §2.2.6 (ties in begin are taken shortest first, i.e. ordered by (begin, end))
    buffer_len = length - 8 - n
    expected = 0
    for info in infos.by_offset():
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
