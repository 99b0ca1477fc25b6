"""Convert the DiMaS authors' ``FM_steering_vecs_OT_*.pt`` files into steermap artifacts.

The legacy file (``fm_steering_generate_OT`` in the authors' code) is a dict::

    mode, kernel, layer_num, low_thresh, high_thresh, low_quantile, high_quantile,
    classifiers:  [SVC(C=0.1, kernel="linear", probability=True)] per step
    ot_couplings: [n * Q diag(1/g) R^T]  (n_high x n_low) per step
    ot_Xs:        [high-tail states]  per step
    ot_Xt:        [low-tail states]   per step

Loading never runs arbitrary pickle code: torch files go through
``torch.load(weights_only=True)`` with only :data:`ALLOWED_GLOBALS` added as safe
globals; plain pickle files (same dict, numpy arrays) through
:class:`RestrictedUnpickler`, whose ``find_class`` refuses everything else.

Gate: scikit-learn's binary ``SVC.predict_proba`` comes from libsvm, which
evaluates Platt's sigmoid on its internal decision value f = -s (s =
``decision_function`` = coef_·h + intercept_): p(classes_[0]) = 1/(1+exp(A f + B)),
so p_high = p(classes_[1]) = 1/(1 + exp(A s - B)) with (A, B) = (probA_, probB_).
The artifact stores w = coef_, b = intercept_ and Platt (A, -B) for ``decrease``
(gate fires on the high tail, the authors' ``prob_high >= 0.5``) or (-A, B) for
``increase`` (fires on the low tail, ``prob_high < 0.5``). (libsvm's iterative
pairwise coupling makes its probabilities differ from the exact sigmoid by up
to ~5e-3, never across 0.5 except within that band.)

Map: the authors apply ``coupling[i] @ Xt`` (high->low) and
``coupling[:, j] / coupling[:, j].sum() @ Xs`` (low->high). The coupling rows
are only approximately normalised (row sums = n * (Q diag(1/g) R^T 1)_i ≈ 1), so
the converter stores exact barycentric images (each row/column divided by its
own mass): identical to the authors' rule for low->high, and equal up to the
row-sum error (recorded in provenance) for high->low.
"""

from __future__ import annotations

import hashlib
import io
import pickle
import zipfile
from pathlib import Path

import numpy as np

from .._version import __version__
from ..errors import ExportError
from ..reference import builder
from .config import DIRECTIONS, StorageConfig, TargetBinding, binding_from_kwargs
from .finalize import ResolvedTarget, finalize
from .provenance import EXPORTER
from .step_tensors import dimas_step_tensors
from .transport import Plan

__all__ = [
    "ALLOWED_GLOBALS",
    "RestrictedUnpickler",
    "restricted_loads",
    "load_legacy",
    "convert_legacy",
    "DEFAULT_HOOKS",
]

#: (module, name) pairs the legacy loaders may resolve. Nothing else is importable.
ALLOWED_GLOBALS = frozenset(
    {
        # numpy array / scalar / dtype reconstruction (numpy 1.x and 2.x module paths)
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy.core.numeric", "_frombuffer"),
        ("numpy._core.numeric", "_frombuffer"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        # protocol-2 bytes encoding
        ("_codecs", "encode"),
        ("collections", "OrderedDict"),
        # the estimators the authors' scripts pickle
        ("sklearn.svm._classes", "SVC"),
        ("sklearn.svm.classes", "SVC"),
        ("sklearn.pipeline", "Pipeline"),
        ("sklearn.preprocessing._data", "StandardScaler"),
        ("sklearn.preprocessing.data", "StandardScaler"),
        ("sklearn.linear_model._ridge", "Ridge"),
        ("sklearn.linear_model.ridge", "Ridge"),
    }
)
# numpy >= 1.25 pickles dtypes as numpy.dtypes.<Name>DType classes in some paths
_NUMPY_DTYPE_CLASSES = (
    "Float16DType",
    "Float32DType",
    "Float64DType",
    "Int8DType",
    "Int16DType",
    "Int32DType",
    "Int64DType",
    "UInt8DType",
    "UInt16DType",
    "UInt32DType",
    "UInt64DType",
    "BoolDType",
)
ALLOWED_GLOBALS = ALLOWED_GLOBALS | {("numpy.dtypes", n) for n in _NUMPY_DTYPE_CLASSES}

DEFAULT_HOOKS = {
    "smolvla": "model.vlm_with_expert.lm_expert.layers.{layer}",
    "pi05": "model.paligemma_with_expert.gemma_expert.model.layers.{layer}",
}
DEFAULT_TOKENS = {"smolvla": ([0], "per-token"), "pi05": (list(range(10)), "majority")}


#: The largest legacy file read (the input bound; the authors' files are a few MB to a few hundred MB).
MAX_LEGACY_BYTES = 4 * 1024**3
#: Array elements a conversion may materialise beyond one per byte of the file: a legacy file
#: stores every element in at least two bytes, so shared references can never justify more.
_ELEMENT_SLACK = 1 << 20
#: The same budget for an in-memory dict passed to convert_legacy (no file to size it by).
_OBJECT_ELEMENTS = 1 << 28
_MAX_STEPS = 1024  # spec §7 max_num_steps
_MAX_STR = 64
_TORCH_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C  # the first pickle of a pre-1.6 torch.save file


def _fail(msg: str) -> ExportError:
    return ExportError("legacy_format", msg)


def _describe(x) -> str:
    """A short, bounded description of a legacy value (never the repr of a container)."""
    if isinstance(x, str):
        return repr(x[:_MAX_STR]) + ("..." if len(x) > _MAX_STR else "")
    if isinstance(x, (bool, float, np.floating)) or (isinstance(x, (int, np.integer)) and abs(int(x)) < 10**18):
        return repr(x)
    return f"a {type(x).__name__}"


def _short(e: BaseException) -> str:
    try:
        text = str(e)
    except Exception:  # noqa: BLE001 - str() of a hostile exception argument
        text = ""
    text = text.splitlines()[0] if text else ""
    return f"{type(e).__name__}: {text[:200]}" if text else type(e).__name__


def _py3_name(module: str, name: str, proto: int) -> tuple[str, str]:
    """Protocol <= 2 pickles name Python 2 modules (``__builtin__``, ``copy_reg``): map them as
    ``pickle.Unpickler(fix_imports=True)`` does, so the allow-list and messages see Python 3 names."""
    if proto < 3:
        import _compat_pickle

        if (module, name) in _compat_pickle.NAME_MAPPING:
            return _compat_pickle.NAME_MAPPING[(module, name)]
        module = _compat_pickle.IMPORT_MAPPING.get(module, module)
    return module, name


def _resolve(module: str, name: str):
    import importlib

    if (module, name) not in ALLOWED_GLOBALS:
        raise ExportError(
            "unsafe_pickle",
            f"legacy file references {module}.{name}, which is not on the allow-list "
            f"(see steermap_export.fit.legacy.ALLOWED_GLOBALS); refusing to load it",
        )
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # numpy.core.* aliases on numpy 2
            obj = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as e:
        raise ExportError("legacy_format", f"cannot import allowed class {module}.{name}: {e}") from None
    return _GUARDS.get(name, lambda f: f)(obj)


def _guard_reconstruct(fn):
    """numpy's ``_reconstruct(cls, shape, dtype)`` allocates ``shape`` before ``__setstate__``
    fills it; numpy's own pickles always pass ``(0,)``. Anything else is refused unallocated."""

    def _reconstruct(cls, shape, dtype, *rest):
        dims = shape if isinstance(shape, tuple) else (shape,)
        if len(dims) > 32 or not all(isinstance(v, int) and 0 <= v <= 1 for v in dims):
            raise _fail(f"numpy array reconstructed with shape {_describe(shape)}; numpy pickles use (0,)")
        return fn(cls, shape, dtype, *rest)

    _reconstruct.__module__, _reconstruct.__qualname__ = fn.__module__, fn.__qualname__
    return _reconstruct


def _guard_encode(fn):
    """``_codecs.encode`` is only how protocol 2 spells bytes: ``encode(str, 'latin1')``."""

    def encode(obj, encoding="utf-8", errors="strict"):
        if not isinstance(obj, str) or encoding not in ("latin1", "latin-1") or errors != "strict":
            raise _fail("pickle calls _codecs.encode other than as encode(str, 'latin1')")
        return fn(obj, encoding)

    encode.__module__, encode.__qualname__ = fn.__module__, fn.__qualname__
    return encode


_GUARDS = {"_reconstruct": _guard_reconstruct, "encode": _guard_encode}

_PUT_OPS = frozenset({"PUT", "BINPUT", "LONG_BINPUT"})


def _scan_pickle(data: bytes, what: str) -> int:
    """Walk the opcodes without executing them: reject what would make the unpickler allocate
    more than the stream holds (a memo index far beyond the opcodes seen, a byte string longer
    than the stream) and streams that do not end in STOP. Returns the protocol (0 without PROTO)."""
    import pickletools

    ops, proto = 0, 0
    try:
        for op, arg, _pos in pickletools.genops(io.BytesIO(data)):
            ops += 1
            if ops == 1 and op.name == "PROTO":
                proto = int(arg)
            if op.name in _PUT_OPS and not 0 <= int(arg) <= ops:
                raise _fail(f"{what}: pickle memo index {int(arg)} after {ops} opcodes (hostile memo)")
    except ExportError:
        raise
    except Exception as e:  # noqa: BLE001 - genops raises ValueError / others on malformed streams
        raise _fail(f"{what} is not a well-formed pickle: {_short(e)}") from None
    return proto


class RestrictedUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` whose ``find_class`` only resolves :data:`ALLOWED_GLOBALS`."""

    #: the stream's protocol (set by :func:`restricted_loads` from its scan; < 3 maps Python 2 names)
    protocol = 5

    def find_class(self, module, name):
        return _resolve(*_py3_name(module, name, self.protocol))

    def persistent_load(self, pid):
        raise ExportError("legacy_format", "pickle uses persistent ids (a torch file?); it needs torch.load")


def _unpickle(fh, what: str, protocol: int):
    try:
        u = RestrictedUnpickler(fh)
        u.protocol = protocol
        return u.load()
    except ExportError:
        raise
    except Exception as e:  # noqa: BLE001 - incl. RecursionError, MemoryError, UnpicklingError, LookupError
        raise _fail(f"{what} is not a loadable pickle: {_short(e)}") from None


def restricted_loads(data: bytes):
    """Unpickle ``data`` with :class:`RestrictedUnpickler` after an opcode scan; every failure is
    an ``ExportError`` (``unsafe_pickle`` for a global outside the allow-list, else ``legacy_format``)."""
    proto = _scan_pickle(data, "legacy pickle")
    return _unpickle(io.BytesIO(data), "legacy pickle", proto)


def _torch_safe_globals():
    import importlib
    import warnings

    objs = []
    for module, name in sorted(ALLOWED_GLOBALS):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)  # numpy.core.* aliases on numpy 2
                obj = getattr(importlib.import_module(module), name)
        except (ImportError, AttributeError):
            continue
        if name in _GUARDS:  # registered under the name the pickle uses
            objs.append((_GUARDS[name](obj), f"{module}.{name}"))
        else:
            objs.append(obj)
    return objs


def _read_input(p: Path) -> bytes:
    """The file's bytes, bounded by :data:`MAX_LEGACY_BYTES` (stat first; chunks for pipes)."""
    import os
    import stat

    try:
        with open(p, "rb") as fh:
            st = os.fstat(fh.fileno())
            regular = stat.S_ISREG(st.st_mode)
            if regular and st.st_size > MAX_LEGACY_BYTES:
                raise ExportError("legacy_format", f"{str(p)!r} is {st.st_size} bytes, over {MAX_LEGACY_BYTES}")
            chunks, total = [], 0
            want = st.st_size + 1 if regular else 1 << 20
            while total <= MAX_LEGACY_BYTES:
                b = fh.read(min(want, MAX_LEGACY_BYTES + 1 - total))
                if not b:
                    break
                chunks.append(b)
                total += len(b)
                want = 1 << 20
    except OSError as e:
        raise ExportError("input_io", f"cannot read {str(p)!r}: {e}") from None
    if total > MAX_LEGACY_BYTES:
        raise ExportError("legacy_format", f"{str(p)!r} is over {MAX_LEGACY_BYTES} bytes")
    return chunks[0] if len(chunks) == 1 else b"".join(chunks)


def _check_zip(raw: bytes, name: str) -> None:
    """A torch.save zip: non-empty, a data.pkl, stored (uncompressed) members within the file."""
    try:
        with zipfile.ZipFile(io.BytesIO(raw)) as zf:
            infos = zf.infolist()
            if not infos:
                raise _fail(f"{name} is an empty zip archive, not a torch.save file")
            if not any(i.filename == "data.pkl" or i.filename.endswith("/data.pkl") for i in infos):
                raise _fail(f"{name} is a zip archive without data.pkl, not a torch.save file")
            total = 0
            for i in infos:
                if i.compress_type != zipfile.ZIP_STORED or i.file_size != i.compress_size:
                    raise _fail(
                        f"{name}: zip member {i.filename[:_MAX_STR]!r} is compressed; torch.save stores members "
                        "uncompressed (refusing to inflate it)"
                    )
                total += i.file_size
            if total > len(raw):
                raise _fail(f"{name}: zip members claim {total} bytes, more than the {len(raw)}-byte file")
            pkl = next(i for i in infos if i.filename == "data.pkl" or i.filename.endswith("/data.pkl"))
            data = zf.read(pkl)
    except ExportError:
        raise
    except Exception as e:  # noqa: BLE001 - zipfile raises BadZipFile, ValueError, ...
        raise _fail(f"{name} is not a readable zip archive: {_short(e)}") from None
    _scan_pickle(data, f"{name} (data.pkl)")


def _torch_load(raw: bytes, name: str):
    import re

    try:
        import torch
    except ImportError:
        raise ExportError(
            "missing_dependency", f"{name} is a torch file; reading it needs torch (pip install torch)"
        ) from None
    try:
        with torch.serialization.safe_globals(_torch_safe_globals()):
            return torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
    except ExportError:
        raise
    except pickle.UnpicklingError as e:
        msg = str(e)
        bad = re.search(r"GLOBAL (\S+) was not an allowed global", msg) or re.search(
            r"whose module (\S+) is blocked", msg
        )
        if bad:
            raise ExportError(
                "unsafe_pickle",
                f"torch file {name} references {bad.group(1)}, which is not on the allow-list "
                "(see steermap_export.fit.legacy.ALLOWED_GLOBALS); refusing to load it",
            ) from None
        inner = msg.split("WeightsUnpickler error:", 1)[-1].strip().split("\n\n", 1)[0].strip()
        raise _fail(f"cannot load torch file {name}: {inner[:300]}") from None
    except Exception as e:  # noqa: BLE001 - torch raises many types for malformed files
        raise _fail(f"cannot load torch file {name}: {_short(e)}") from None


def load_legacy(path, raw: bytes | None = None):
    """Load a legacy DiMaS file (torch zip/legacy format, or plain pickle) without unsafe unpickling.

    Returns ``(obj, fmt)`` with ``fmt`` in {"torch", "torch-legacy", "pickle"}. Every failure is
    an ``ExportError``: ``unsafe_pickle`` (a global outside the allow-list), ``legacy_format``
    (anything else), ``input_io``, ``missing_dependency``.
    """
    p = Path(path)
    if raw is None:
        raw = _read_input(p)
    name = repr(str(p))
    if raw[:4] == b"PK\x03\x04" or raw[:4] == b"PK\x05\x06" or zipfile.is_zipfile(io.BytesIO(raw)):
        _check_zip(raw, name)
        return _torch_load(raw, name), "torch"
    fh = io.BytesIO(raw)
    proto = _scan_pickle(raw, name)  # the first pickle of the stream
    first = _unpickle(fh, name, proto)
    if type(first) is int and first == _TORCH_LEGACY_MAGIC and fh.tell() < len(raw):
        return _torch_load(raw, name), "torch-legacy"  # pre-1.6 torch.save: magic, version, sys info, data
    return first, "pickle"


class _Budget:
    """Array elements the conversion may still materialise (see :data:`_ELEMENT_SLACK`)."""

    def __init__(self, elements: int) -> None:
        self.left = elements

    def take(self, n: int, what: str) -> None:
        if n > self.left:
            raise _fail(f"{what}: {n} elements is more than the file can hold (hostile shared references?)")
        self.left -= n


def _is_number(x) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))


def _list_shape(x, what: str, budget: _Budget, max_ndim: int, expect=None) -> tuple[int, ...]:
    """Shape of a rectangular nested list of numbers, found level by level (no recursion, shared
    references counted once per use, checked against ``budget`` before a level is expanded)."""
    shape: list[int] = []
    level = [x]
    while level and isinstance(level[0], (list, tuple)):
        if len(shape) == max_ndim:
            raise _fail(f"{what} is nested deeper than {max_ndim} levels")
        width = len(level[0])
        if expect is not None and width != expect[len(shape)]:
            raise _fail(f"{what} has {width} entries at level {len(shape)}, expected {expect[len(shape)]}")
        budget.take(len(level) * width, what)
        nxt = []
        for item in level:
            if not isinstance(item, (list, tuple)) or len(item) != width:
                raise _fail(f"{what} is a ragged nested list")
            nxt.extend(item)
        shape.append(width)
        level = nxt
    if not all(_is_number(v) for v in level):
        raise _fail(f"{what} holds non-numeric entries")
    return tuple(shape)


def _np(x, what, budget: _Budget | None = None, ndim: int = 2, shape=None):
    """``x`` (ndarray, torch tensor or nested list) as an f64 array of ``ndim`` dimensions (and
    ``shape`` if given); shape and size are checked (against ``budget``) before anything is
    converted or expanded."""
    budget = budget or _Budget(_OBJECT_ELEMENTS)

    def check_shape(got):
        if shape is not None and tuple(got) != tuple(shape):
            raise _fail(f"{what} has shape {tuple(got)}, expected {tuple(shape)}")

    if hasattr(x, "detach") and hasattr(x, "numel"):  # torch tensor
        if x.dim() != ndim:
            raise _fail(f"{what} is a tensor of {x.dim()} dimensions, expected {ndim}")
        check_shape(x.shape)
        budget.take(int(x.numel()), what)
        if not (x.dtype.is_floating_point or str(x.dtype).startswith(("torch.int", "torch.uint"))):
            raise _fail(f"{what} is not a numeric tensor ({x.dtype})")
        return x.detach().cpu().double().numpy().copy()
    if isinstance(x, np.ndarray):
        if x.ndim != ndim:
            raise _fail(f"{what} has {x.ndim} dimensions, expected {ndim}")
        check_shape(x.shape)
        budget.take(int(x.size), what)
        if x.dtype.kind not in "fiu":
            raise _fail(f"{what} is not a numeric array (dtype {x.dtype})")
        return x.astype(np.float64)
    if isinstance(x, (list, tuple)):
        got = _list_shape(x, what, budget, ndim, shape)
        if len(got) != ndim:
            raise _fail(f"{what} is a nested list of {len(got)} levels, expected {ndim}")
        try:
            return np.asarray(x, dtype=np.float64).reshape(got)
        except (OverflowError, ValueError, TypeError) as e:
            raise _fail(f"{what}: {_short(e)}") from None
    raise _fail(f"{what} is not a numeric array (got {type(x).__name__})")


def _real(x, what: str) -> float:
    """A legacy scalar (Python / numpy / 0-d or 1-element array or tensor) as a finite float."""
    if hasattr(x, "detach") and hasattr(x, "numel"):
        if x.numel() != 1 or not x.dtype.is_floating_point:
            raise _fail(f"{what} is not a scalar (a tensor of {x.numel()} elements)")
        x = float(x.detach().cpu().reshape(-1)[0])
    elif isinstance(x, np.ndarray):
        if x.size != 1 or x.dtype.kind not in "fiu":
            raise _fail(f"{what} is not a scalar (an array of {x.size} elements)")
        x = x.reshape(-1)[0]
    if not _is_number(x):
        raise _fail(f"{what} is {_describe(x)}, not a number")
    try:
        v = float(x)
    except OverflowError:
        raise _fail(f"{what} overflows a float") from None
    if not np.isfinite(v):
        raise _fail(f"{what} is not finite")
    return v


def _short_str(x, what: str) -> str | None:
    if x is None:
        return None
    if not isinstance(x, str) or len(x) > _MAX_STR:
        raise _fail(f"{what} is {_describe(x)}, expected a short string")
    return x


def _layer_num(x) -> int | None:
    if x is None:
        return None
    if not isinstance(x, (int, np.integer)) or isinstance(x, (bool, np.bool_)) or not 0 <= int(x) < 1 << 20:
        raise _fail(f"layer_num is {_describe(x)}, expected a layer index")
    return int(x)


def _svc_array(d: dict, keys, what: str, budget: _Budget, ndim: int) -> np.ndarray:
    for k in keys:
        if k in d:
            return _np(d[k], f"{what}.{k}", budget, ndim)
    raise _fail(f"{what} lacks {keys[0]} (not a fitted SVC)")


def _classifier(obj, m, budget: _Budget | None = None):
    what = f"classifiers[{m}]"
    if isinstance(obj, (bytes, bytearray)):
        obj = restricted_loads(bytes(obj))
    try:
        from sklearn.svm import SVC
    except ImportError:  # pragma: no cover
        raise ExportError("missing_dependency", "scikit-learn is needed to read the legacy classifiers") from None
    if not isinstance(obj, SVC):
        raise ExportError(
            "legacy_format",
            f"{what} is a {type(obj).__name__}; only SVC(kernel='linear', probability=True) "
            "gates (mode='classifier') can be converted",
        )
    d = obj.__dict__  # read the fitted state directly: no property runs on unvalidated attributes
    kernel = d.get("kernel")
    if kernel != "linear":
        raise _fail(f"{what} has kernel {_describe(kernel)}; only linear gates are supported")
    if d.get("_sparse", False) is not False:
        raise _fail(f"{what} was fitted on sparse input; only dense SVCs are supported")
    classes = _svc_array(d, ("classes_",), what, budget, 1)
    if classes.shape != (2,):
        raise _fail(f"{what} is not a binary classifier ({classes.shape[0]} classes)")
    sv = _svc_array(d, ("support_vectors_",), what, budget, 2)
    dual = _svc_array(d, ("dual_coef_",), what, budget, 2)
    if dual.shape != (1, sv.shape[0]):
        raise _fail(f"{what}: dual coefficients {dual.shape} do not match {sv.shape[0]} support vectors")
    intercept = _svc_array(d, ("intercept_",), what, budget, 1)
    # the libsvm Platt parameters live in _probA/_probB (probA_/probB_ in old scikit-learn)
    probA = _svc_array(d, ("_probA", "probA_"), what, budget, 1) if ("_probA" in d or "probA_" in d) else None
    probB = _svc_array(d, ("_probB", "probB_"), what, budget, 1) if ("_probB" in d or "probB_" in d) else None
    if probA is None or probB is None or probA.size != 1 or probB.size != 1:
        raise ExportError("legacy_format", f"{what} has no Platt model (fitted without probability=True)")
    if intercept.size != 1:
        raise _fail(f"{what} has {intercept.size} intercepts, expected 1")
    w = (dual @ sv).reshape(-1)  # = SVC.coef_ (BaseSVC._get_coef, binary)
    return w, float(intercept[0]), float(probA[0]), float(probB[0])


def _infer_feature(path: str | None):
    name = Path(path).name.lower() if path else ""
    if "eef_height" in name or "z_displacement" in name or "z-displacement" in name or "height" in name:
        return "z-displacement", "abs(dz)"
    if "speed" in name:
        return "speed", "sqrt(dx^2+dy^2+dz^2)"
    return None, None


_STEP_LISTS = ("classifiers", "ot_couplings", "ot_Xs", "ot_Xt")


def _read_legacy(src) -> tuple[dict, str | None, str, str | None, _Budget]:
    """(legacy dict, path, format, sha256, element budget) of a path or an already loaded dict."""
    if not isinstance(src, (str, Path)):
        obj, path, fmt, sha, budget = src, None, "object", None, _Budget(_OBJECT_ELEMENTS)
    else:
        path = str(src)
        raw = _read_input(Path(src))
        sha = hashlib.sha256(raw).hexdigest()
        budget = _Budget(len(raw) + _ELEMENT_SLACK)
        obj, fmt = load_legacy(src, raw)
        del raw
    if not isinstance(obj, dict):
        raise ExportError("legacy_format", f"legacy file holds a {type(obj).__name__}, expected a dict")
    need = ("low_thresh", "high_thresh") + _STEP_LISTS
    missing = [k for k in need if k not in obj]
    if missing:
        raise ExportError("legacy_format", f"legacy dict lacks {missing}; is this an FM_steering_vecs_OT_*.pt file?")
    mode = obj.get("mode", "classifier")
    if not isinstance(mode, str) or mode != "classifier":
        raise ExportError("legacy_format", f"mode {_describe(mode)}: only mode='classifier' files have a usable gate")
    for k in _STEP_LISTS:
        if not isinstance(obj[k], (list, tuple)):
            raise _fail(f"{k} is {_describe(obj[k])}, expected a list with one entry per step")
    return obj, path, fmt, sha, budget


def _num_steps(obj: dict) -> int:
    cps = obj["ot_couplings"]
    filled = [not isinstance(c, int) for c in cps]
    M = filled.index(False) if False in filled else len(cps)
    if M == 0 or any(filled[M:]):
        first_gap = filled.index(False) if False in filled else M
        raise ExportError(
            "legacy_format",
            f"ot_couplings must be filled for steps 0..M-1 without gaps ({sum(filled)} of {len(filled)} "
            f"filled, first unfilled at {first_gap})",
        )
    if M > _MAX_STEPS:
        raise _fail(f"{M} steps, more than max_num_steps {_MAX_STEPS}")
    if any(len(obj[k]) < M for k in ("classifiers", "ot_Xs", "ot_Xt")):
        raise ExportError("legacy_format", "classifiers / ot_Xs / ot_Xt are shorter than ot_couplings")
    return M


def _legacy_target(t: TargetBinding, layer_num) -> ResolvedTarget:
    """The binding with the legacy defaults: layer from ``layer_num``, hook/tokens per policy type."""
    layer = t.layer
    if layer is None and isinstance(layer_num, (int, np.integer)):
        layer = int(layer_num)
    hook = t.hook
    if hook is None:
        if t.policy_type in DEFAULT_HOOKS and layer is not None:
            hook = DEFAULT_HOOKS[t.policy_type].format(layer=layer)
        else:
            raise ExportError("invalid_argument", "hook is required (no default for this policy_type / layer)")
    dtok, dagg = DEFAULT_TOKENS.get(t.policy_type, ([0], "per-token"))
    tokens = list(t.tokens) if t.tokens is not None else dtok
    return ResolvedTarget(
        t.policy_id, t.policy_type, hook, layer, tokens, t.aggregation or dagg, t.activation_dtype or "f32"
    )


def _convert_step(obj: dict, m: int, direction: str, storage: StorageConfig, d: int | None, budget=None):
    """(gate + map tensors, coupling row-sum error, n_source, n_target, d) of step ``m``."""
    Xs, Xt = _np(obj["ot_Xs"][m], f"ot_Xs[{m}]", budget), _np(obj["ot_Xt"][m], f"ot_Xt[{m}]", budget)
    if Xs.shape[1] != Xt.shape[1] or not len(Xs) or not len(Xt):
        raise ExportError(
            "legacy_format", f"step {m}: Xs {Xs.shape} and Xt {Xt.shape} are not two sample sets of one size"
        )
    # the coupling's shape is checked before it is converted (shared-reference rows are never expanded)
    C = _np(obj["ot_couplings"][m], f"ot_couplings[{m}]", budget, shape=(len(Xs), len(Xt)))
    w, b, A, B = _classifier(obj["classifiers"][m], m, budget)
    d = Xs.shape[1] if d is None else d
    if Xs.shape[1] != d or w.shape != (d,):
        raise ExportError("legacy_format", f"step {m}: hidden size differs (Xs {Xs.shape[1]}, gate {w.shape}, d {d})")
    for nm, a in (("coupling", C), ("Xs", Xs), ("Xt", Xt), ("gate", w)):
        if not np.all(np.isfinite(a)):
            raise ExportError("input_non_finite", f"step {m}: legacy {nm} holds NaN/Inf")
    if np.any(C < 0):
        raise ExportError("legacy_format", f"step {m}: coupling has negative entries")
    row_err = float(np.max(np.abs(C.sum(axis=1) - 1.0)))
    if direction == "decrease":  # source = high (Xs); gate p_high = 1/(1+exp(A s - B))
        platt, plan, src, tgt = (A, -B), Plan("dense", C.shape, dense=C), Xs, Xt
    else:  # source = low (Xt); p_low = 1/(1+exp(-A s + B)); columns of the coupling
        platt, plan, src, tgt = (-A, B), Plan("dense", C.T.shape, dense=np.ascontiguousarray(C.T)), Xt, Xs
    tensors = builder.gate_tensors(m, w, b, platt=platt)
    t, _ = dimas_step_tensors(
        m, src, plan, tgt, store_plan=storage.plan, store_targets=storage.plan, dtype=storage.dtype
    )
    return tensors | t, row_err, len(src), len(tgt), d


def _legacy_provenance(obj: dict, path, fmt, sha, row_err, n_src, n_tgt) -> dict:
    """Only validated fields of the legacy dict reach the provenance (never a free-form object)."""
    layer_num = _layer_num(obj.get("layer_num"))
    return {
        "exporter": EXPORTER,
        "exporter_version": __version__,
        "legacy_source": {
            "file": Path(path).name if path else None,
            "sha256": sha,
            "format": fmt,
            "mode": _short_str(obj.get("mode"), "mode"),
            "kernel": _short_str(obj.get("kernel"), "kernel"),
            "layer_num": layer_num,
            "authors_hook": f"model.vlm_with_expert.layer_hooks.1.{layer_num}" if layer_num is not None else None,
            "low_quantile": _real(obj.get("low_quantile", 0.25), "low_quantile"),
            "high_quantile": _real(obj.get("high_quantile", 0.75), "high_quantile"),
            "coupling_row_sum_max_error": row_err,
            "note": "images are exact barycentric projections; the authors' high->low rule used the "
            "unnormalised coupling rows (n * Q diag(1/g) R^T), equal up to coupling_row_sum_max_error",
        },
        "solver": {
            "name": "pot-lowrank",
            "params": {"reg": 1e-4, "numItermax": 5000},
            "iterations": None,
            "converged": None,
            "marginal_error": None,
        },
        "samples": {"source": n_src, "target": n_tgt},
        "gate": {"model": "SVC(kernel='linear', probability=True) (legacy libsvm Platt)"},
    }


def convert_legacy(
    src,
    direction: str,
    *,
    target: TargetBinding | None = None,
    storage: StorageConfig | None = None,
    feature: str | None = None,
    feature_definition: str | None = None,
    alpha: float = 0.5,
    **binding,
):
    """Convert a legacy DiMaS dict (or a path to one) into an artifact for ``direction``.

    ``target``/``storage``: as for :class:`~steermap_export.fit.FitConfig` (``policy_id`` and
    ``policy_type`` are required; hook, tokens and aggregation default per policy type). For one
    release the flat keywords of 0.1 (``policy_id=``, ``store_plan=``, ``storage_dtype=``, ...)
    are accepted instead.
    """
    if binding:
        if target is not None or storage is not None:
            raise TypeError("pass either target=/storage= or flat keywords, not both")
        target, storage = binding_from_kwargs(binding)
    target, storage = target or TargetBinding(), storage or StorageConfig()
    if direction not in DIRECTIONS:
        raise ExportError("invalid_argument", f"direction must be one of {DIRECTIONS}, got {direction!r}")
    if not target.policy_id or not target.policy_type:
        raise ExportError("invalid_argument", "convert_legacy needs policy_id and policy_type")
    try:
        return _convert(src, direction, target, storage, feature, feature_definition, alpha)
    except ExportError:
        raise
    except (RecursionError, MemoryError, ValueError, TypeError, LookupError, AttributeError, OverflowError) as e:
        # a last resort: every known path raises its own legacy_format error first
        raise _fail(f"legacy file has an unexpected layout: {_short(e)}") from None


def _convert(src, direction, target, storage, feature, feature_definition, alpha):
    obj, path, fmt, sha, budget = _read_legacy(src)
    M = _num_steps(obj)
    resolved = _legacy_target(target, _layer_num(obj.get("layer_num")))
    if feature is None:
        feature, fdef = _infer_feature(path)
        feature_definition = feature_definition or fdef
        if feature is None:
            raise ExportError("invalid_argument", "feature name is required (cannot infer it from the file name)")
    q_low, q_high = _real(obj["low_thresh"], "low_thresh"), _real(obj["high_thresh"], "high_thresh")
    tau = _real(obj.get("low_quantile", 0.25), "low_quantile")
    if not 0 < tau <= 0.5:
        raise ExportError("legacy_format", f"low_quantile {tau!r} is not a valid tau in (0, 0.5]")
    tensors, d, row_err, n_src, n_tgt = {}, None, [], [], []
    for m in range(M):
        t, err, ns, nt, d = _convert_step(obj, m, direction, storage, d, budget)
        tensors |= t
        row_err.append(err)
        n_src.append(ns)
        n_tgt.append(nt)
    return finalize(
        tensors,
        target=resolved,
        storage=storage,
        deep=bool(storage.plan),
        provenance=_legacy_provenance(obj, path, fmt, sha, row_err, n_src, n_tgt),
        hidden_size=d,
        num_steps=M,
        feature_name=feature,
        feature_definition=feature_definition,
        tau=tau,
        q_low=q_low,
        q_high=q_high,
        direction=direction,
        method="dimas",
        alpha=alpha,
        calibration="platt",
        threshold=0.5,
        plan="dense" if storage.plan else "none",
    )
