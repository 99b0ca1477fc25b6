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
            return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as e:
        raise ExportError("legacy_format", f"cannot import allowed class {module}.{name}: {e}") from None


class RestrictedUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` whose ``find_class`` only resolves :data:`ALLOWED_GLOBALS`."""

    def find_class(self, module, name):
        return _resolve(module, name)

    def persistent_load(self, pid):
        raise ExportError("legacy_format", "pickle uses persistent ids (a torch file?); it needs torch.load")


def restricted_loads(data: bytes):
    return RestrictedUnpickler(io.BytesIO(data)).load()


def _torch_safe_globals():
    import importlib
    import warnings

    objs = []
    for module, name in sorted(ALLOWED_GLOBALS):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)  # numpy.core.* aliases on numpy 2
                objs.append(getattr(importlib.import_module(module), name))
        except (ImportError, AttributeError):
            continue
    return objs


def load_legacy(path):
    """Load a legacy DiMaS file (torch zip/legacy format, or plain pickle) without unsafe unpickling.

    Returns ``(obj, fmt)`` with ``fmt`` in {"torch", "pickle"}.
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise ExportError("input_io", f"cannot read {str(p)!r}: {e}") from None
    if zipfile.is_zipfile(io.BytesIO(raw)):
        fmt = "torch"
    else:
        try:
            return restricted_loads(raw), "pickle"
        except ExportError as e:
            if e.code != "legacy_format":
                raise
            fmt = "torch"  # pre-1.6 torch serialization (persistent ids)
        except (pickle.UnpicklingError, EOFError, ValueError, TypeError) as e:
            raise ExportError("legacy_format", f"{str(p)!r} is neither a torch file nor a pickle: {e}") from None
    try:
        import torch
    except ImportError:
        raise ExportError(
            "missing_dependency", f"{str(p)!r} is a torch file; reading it needs torch (pip install torch)"
        ) from None
    try:
        with torch.serialization.safe_globals(_torch_safe_globals()):
            obj = torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        raise ExportError("unsafe_pickle", f"torch.load(weights_only=True) refused {str(p)!r}: {e}") from None
    except ExportError:
        raise
    except Exception as e:  # noqa: BLE001 - torch raises many types for malformed files
        raise ExportError("legacy_format", f"cannot load torch file {str(p)!r}: {type(e).__name__}: {e}") from None
    return obj, fmt


def _np(x, what):
    if hasattr(x, "detach"):  # torch tensor
        x = x.detach().cpu().float().numpy()
    a = np.asarray(x)
    if a.dtype.kind not in "fiu":
        raise ExportError("legacy_format", f"{what} is not a numeric array (got {type(x).__name__})")
    return a.astype(np.float64)


def _classifier(obj, m):
    if isinstance(obj, (bytes, bytearray)):
        obj = restricted_loads(bytes(obj))
    try:
        from sklearn.svm import SVC
    except ImportError:  # pragma: no cover
        raise ExportError("missing_dependency", "scikit-learn is needed to read the legacy classifiers") from None
    if not isinstance(obj, SVC):
        raise ExportError(
            "legacy_format",
            f"classifiers[{m}] is a {type(obj).__name__}; only SVC(kernel='linear', probability=True) "
            "gates (mode='classifier') can be converted",
        )
    if getattr(obj, "kernel", None) != "linear":
        raise ExportError(
            "legacy_format", f"classifiers[{m}] has kernel {obj.kernel!r}; only linear gates are supported"
        )
    classes = list(getattr(obj, "classes_", []))
    if len(classes) != 2:
        raise ExportError("legacy_format", f"classifiers[{m}] is not a binary classifier (classes {classes})")
    # the libsvm Platt parameters live in _probA/_probB (probA_/probB_ are deprecated views of them)
    probA = np.asarray(obj.__dict__["_probA"] if "_probA" in obj.__dict__ else getattr(obj, "probA_", [])).reshape(-1)
    probB = np.asarray(obj.__dict__["_probB"] if "_probB" in obj.__dict__ else getattr(obj, "probB_", [])).reshape(-1)
    if probA.size != 1 or probB.size != 1:
        raise ExportError("legacy_format", f"classifiers[{m}] has no Platt model (fitted without probability=True)")
    w = np.asarray(obj.coef_, dtype=np.float64).reshape(-1)
    b = float(np.asarray(obj.intercept_).reshape(-1)[0])
    return w, b, float(probA[0]), float(probB[0])


def _infer_feature(path: str | None):
    name = Path(path).name.lower() if path else ""
    if "eef_height" in name or "z_displacement" in name or "z-displacement" in name or "height" in name:
        return "z-displacement", "abs(dz)"
    if "speed" in name:
        return "speed", "sqrt(dx^2+dy^2+dz^2)"
    return None, None


def _read_legacy(src) -> tuple[dict, str | None, str, str | None]:
    """(legacy dict, path, format, sha256) of a path or an already loaded dict."""
    if not isinstance(src, (str, Path)):
        obj, path, fmt, sha = src, None, "object", None
    else:
        path = str(src)
        try:
            sha = hashlib.sha256(Path(src).read_bytes()).hexdigest()
        except OSError as e:
            raise ExportError("input_io", f"cannot read {path!r}: {e}") from None
        obj, fmt = load_legacy(src)
    if not isinstance(obj, dict):
        raise ExportError("legacy_format", f"legacy file holds a {type(obj).__name__}, expected a dict")
    need = ("classifiers", "ot_couplings", "ot_Xs", "ot_Xt", "low_thresh", "high_thresh")
    missing = [k for k in need if k not in obj]
    if missing:
        raise ExportError("legacy_format", f"legacy dict lacks {missing}; is this an FM_steering_vecs_OT_*.pt file?")
    if obj.get("mode", "classifier") != "classifier":
        raise ExportError("legacy_format", f"mode {obj.get('mode')!r}: only mode='classifier' files have a usable gate")
    return obj, path, fmt, sha


def _num_steps(obj: dict) -> int:
    cps = list(obj["ot_couplings"])
    filled = [not isinstance(c, int) for c in cps]
    M = filled.index(False) if False in filled else len(cps)
    if M == 0 or any(filled[M:]):
        raise ExportError(
            "legacy_format", f"ot_couplings must be filled for steps 0..M-1 without gaps (filled: {filled})"
        )
    if any(len(list(obj[k])) < M for k in ("classifiers", "ot_Xs", "ot_Xt")):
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


def _convert_step(obj: dict, m: int, direction: str, storage: StorageConfig, d: int | None):
    """(gate + map tensors, coupling row-sum error, n_source, n_target, d) of step ``m``."""
    w, b, A, B = _classifier(obj["classifiers"][m], m)
    C = _np(obj["ot_couplings"][m], f"ot_couplings[{m}]")
    Xs, Xt = _np(obj["ot_Xs"][m], f"ot_Xs[{m}]"), _np(obj["ot_Xt"][m], f"ot_Xt[{m}]")
    if C.ndim != 2 or Xs.ndim != 2 or Xt.ndim != 2 or C.shape != (len(Xs), len(Xt)) or Xs.shape[1] != Xt.shape[1]:
        raise ExportError("legacy_format", f"step {m}: coupling {C.shape} does not match Xs {Xs.shape} x Xt {Xt.shape}")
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
    layer_num = obj.get("layer_num")
    return {
        "exporter": EXPORTER,
        "exporter_version": __version__,
        "legacy_source": {
            "file": Path(path).name if path else None,
            "sha256": sha,
            "format": fmt,
            "mode": obj.get("mode"),
            "kernel": obj.get("kernel"),
            "layer_num": layer_num if isinstance(layer_num, (int, np.integer)) else None,
            "authors_hook": f"model.vlm_with_expert.layer_hooks.1.{layer_num}" if layer_num is not None else None,
            "low_quantile": obj.get("low_quantile", 0.25),
            "high_quantile": obj.get("high_quantile", 0.75),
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
    obj, path, fmt, sha = _read_legacy(src)
    M = _num_steps(obj)
    resolved = _legacy_target(target, obj.get("layer_num"))
    if feature is None:
        feature, fdef = _infer_feature(path)
        feature_definition = feature_definition or fdef
        if feature is None:
            raise ExportError("invalid_argument", "feature name is required (cannot infer it from the file name)")
    q_low, q_high = float(obj["low_thresh"]), float(obj["high_thresh"])
    lq = obj.get("low_quantile", 0.25)
    tau = float(lq)
    if not 0 < tau <= 0.5:
        raise ExportError("legacy_format", f"low_quantile {lq!r} is not a valid tau in (0, 0.5]")
    tensors, d, row_err, n_src, n_tgt = {}, None, [], [], []
    for m in range(M):
        t, err, ns, nt, d = _convert_step(obj, m, direction, storage, d)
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
