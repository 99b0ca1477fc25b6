"""encode / decode / read_file / write_file (spec §2–§4, §9)."""

from __future__ import annotations

import os
import stat
import tempfile

import numpy as np

from .artifact import Artifact, spec_dtype
from .container import NUMPY_DTYPES, parse_container, write_container
from .errors import ErrorCode, SteermapError
from .halfprec import BF16Array
from .limits import Limits
from .manifest import METADATA_KEY, canonical_manifest_json, manifest_text, parse_manifest, validate_manifest
from .tensors import TensorSource, check_tensors, required_tensors


def _to_raw(name: str, value) -> tuple[str, tuple[int, ...], np.ndarray]:
    if isinstance(value, BF16Array):
        return "BF16", value.shape, np.ascontiguousarray(value.bits, dtype="<u2")
    arr = np.asarray(value)
    try:
        dt = spec_dtype(arr)
    except TypeError as e:
        raise SteermapError(ErrorCode.DTYPE_MISMATCH, f"tensor {name}: {e}") from None
    return dt, arr.shape, np.ascontiguousarray(arr, dtype=np.dtype(NUMPY_DTYPES[dt]))


def encode_unchecked(manifest: dict | str, tensors: dict) -> bytes:
    """Serialise without validation (manifest dict -> canonical JSON; a str is stored verbatim)."""
    text = manifest if isinstance(manifest, str) else canonical_manifest_json(manifest)
    raw = {name: _to_raw(name, v) for name, v in tensors.items()}
    return write_container(raw, {METADATA_KEY: text})


def encode(artifact: Artifact, limits: Limits = Limits()) -> bytes:
    """Deterministic bytes for ``artifact``; raises SteermapError if it would not decode."""
    data = encode_unchecked(artifact.manifest, artifact.tensors)
    decode(data, limits)  # the same rules as a reader
    return data


def decode(data: bytes | bytearray | memoryview, limits: Limits = Limits()) -> Artifact:
    """Full validation per §2–§4 (not §4.4 deep); raises SteermapError."""
    container = parse_container(data, limits)
    manifest = parse_manifest(manifest_text(container.metadata), limits)
    validate_manifest(manifest, limits)
    cache: dict[str, np.ndarray] = {}

    def values(name: str) -> np.ndarray:
        if name not in cache:
            cache[name] = container.array(name)
        return cache[name]

    check_tensors(manifest, TensorSource(container.dtypes, container.shapes, values), limits)
    # The artifact is what §4.1 lists for this manifest (§9.2); unknown tensors are ignored
    # (§3.5) and not materialised (a header may hold ~250 k of them, §7).
    tensors = {}
    for req in sorted(
        (r for m in range(manifest["target"]["num_steps"]) for r in required_tensors(manifest, m)),
        key=lambda r: r.name,
    ):
        arr = values(req.name)
        tensors[req.name] = BF16Array(arr) if container.tensors.dtype(req.name) == "BF16" else arr
    return Artifact(manifest, tensors)


_READ_CHUNK = 1 << 20


def _read_bounded(fh, limit: int, size_hint: int | None) -> bytes:
    """At most ``limit + 1`` bytes of ``fh``: never more buffer than the file holds (plus a chunk).

    A regular file is read in one call sized by its ``stat`` size (+ 1, to see a file that grew);
    anything else (pipe, character device) in bounded chunks, stopping once past ``limit``.
    """
    first = _READ_CHUNK if size_hint is None else size_hint + 1
    data = fh.read(min(first, limit + 1))
    if len(data) < min(first, limit + 1) and size_hint is not None:
        return data  # a regular file, read to its end in one call
    if not data or len(data) > limit:
        return data
    buf = bytearray(data)
    del data
    while len(buf) <= limit:
        chunk = fh.read(min(_READ_CHUNK, limit + 1 - len(buf)))
        if not chunk:
            break
        buf += chunk
    return bytes(buf)


def read_file(path, limits: Limits = Limits()) -> Artifact:
    """Read and decode a file; ``max_file_bytes`` is checked before reading (``stat`` for a
    regular file) and while reading (anything else), so no more than the file holds, and never
    more than ``max_file_bytes + 1`` bytes, is read into memory."""
    try:
        with open(path, "rb") as fh:
            st = os.fstat(fh.fileno())
            regular = stat.S_ISREG(st.st_mode)
            if regular and st.st_size > limits.max_file_bytes:
                raise SteermapError(
                    ErrorCode.LIMIT_EXCEEDED,
                    f"file is {st.st_size} bytes, max_file_bytes is {limits.max_file_bytes}",
                )
            data = _read_bounded(fh, limits.max_file_bytes, st.st_size if regular else None)
    except OSError as e:
        raise SteermapError(ErrorCode.IO, f"cannot read {os.fspath(path)}: {e}") from None
    if len(data) > limits.max_file_bytes:
        raise SteermapError(ErrorCode.LIMIT_EXCEEDED, f"file exceeds max_file_bytes {limits.max_file_bytes}")
    return decode(data, limits)


def _target_mode(path: str) -> int:
    """Keep an existing file's mode; otherwise 0o666 minus the umask (mkstemp uses 0o600)."""
    try:
        return os.stat(path).st_mode & 0o7777
    except OSError:
        mask = os.umask(0)
        os.umask(mask)
        return 0o666 & ~mask


def write_bytes_atomic(path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same directory + os.replace."""
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(dir=directory, prefix="." + os.path.basename(path) + ".", suffix=".tmp")
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, _target_mode(path))
        os.replace(tmp, path)
        tmp = None
    except OSError as e:
        raise SteermapError(ErrorCode.IO, f"cannot write {path}: {e}") from None
    finally:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass


def write_file(path, artifact: Artifact, limits: Limits = Limits()) -> None:
    """Validate, encode and atomically write ``artifact`` to ``path``."""
    write_bytes_atomic(path, encode(artifact, limits))
