"""The manifest (spec §3): extraction, strict parsing, validation in spec order, and the
canonical serialisation of §9."""

from __future__ import annotations

import json
import re

import numpy as np

from .container import U64_LIMIT, NegativeZero, strict_json_loads
from .errors import ErrorCode, SteermapError
from .limits import Limits

FORMAT = "steermap"
FORMAT_VERSION = "1.1"
METADATA_KEY = "steermap"

KNOWN_FEATURES = frozenset({"half-precision"})

ACTIVATION_DTYPES = ("f32", "f16", "bf16")
DIRECTIONS = ("decrease", "increase")
METHODS = ("dimas", "mean-difference", "regression")
GATE_KINDS = ("linear",)
CALIBRATIONS = ("none", "platt")
AGGREGATIONS = ("per-token", "majority", "token-mean")
PLANS = ("none", "dense", "low-rank", "sparse")

_VERSION_RE = re.compile(r"(0|[1-9][0-9]*)\.(0|[1-9][0-9]*)")
_I64_MIN = -(1 << 63)
_I64_LIMIT = 1 << 63


# ---------------------------------------------------------------- §3.1 extraction / parsing


def manifest_text(metadata: dict[str, str] | None) -> str:
    """The manifest string from ``__metadata__`` (§3.1) or ``missing_manifest``."""
    if metadata is None:
        raise SteermapError(ErrorCode.MISSING_MANIFEST, "no __metadata__ in the header")
    if METADATA_KEY not in metadata:
        raise SteermapError(ErrorCode.MISSING_MANIFEST, "no 'steermap' key in __metadata__")
    return metadata[METADATA_KEY]


def parse_manifest(text: str, limits: Limits = Limits()) -> dict:
    """§3.1: length limit, strict JSON, object."""
    size = len(text.encode("utf-8"))
    if size > limits.max_manifest_bytes:
        raise SteermapError(
            ErrorCode.LIMIT_EXCEEDED,
            f"manifest is {size} bytes, max_manifest_bytes is {limits.max_manifest_bytes}",
        )
    try:
        value = strict_json_loads(text)
    except (ValueError, RecursionError) as e:
        raise SteermapError(ErrorCode.INVALID_MANIFEST, f"manifest is not strict JSON: {e}") from None
    if not isinstance(value, dict):
        raise SteermapError(ErrorCode.INVALID_MANIFEST, "manifest is not a JSON object")
    return value


# ---------------------------------------------------------------- types (§3.3)


def is_string(v) -> bool:
    return isinstance(v, str) and len(v) > 0


def is_uint(v) -> bool:
    return type(v) is int and 0 <= v < U64_LIMIT


def is_integer(v) -> bool:
    return type(v) is int and _I64_MIN <= v < _I64_LIMIT


def is_number(v) -> bool:
    return type(v) in (int, float, NegativeZero)


def is_bool(v) -> bool:
    return type(v) is bool


_MISSING = object()


class _Fields:
    """Type/presence checking helper that reports paths like ``target.hidden_size``."""

    def __init__(self, root: dict) -> None:
        self.root = root

    @staticmethod
    def fail(msg: str) -> SteermapError:
        return SteermapError(ErrorCode.INVALID_MANIFEST, msg)

    def obj(self, parent: dict, key: str, path: str) -> dict:
        v = parent.get(key, _MISSING)
        if v is _MISSING:
            raise self.fail(f"missing required field {path}")
        if not isinstance(v, dict):
            raise self.fail(f"{path} must be an object")
        return v

    def field(self, parent: dict, key: str, path: str, check, what: str, required: bool = True):
        v = parent.get(key, _MISSING)
        if v is _MISSING:
            if required:
                raise self.fail(f"missing required field {path}")
            return None
        if not check(v):
            raise self.fail(f"{path} must be {what}, got {_short(v)}")
        return v

    def enum(self, parent: dict, key: str, path: str, options) -> str:
        v = parent.get(key, _MISSING)
        if v is _MISSING:
            raise self.fail(f"missing required field {path}")
        if not isinstance(v, str) or v not in options:
            raise self.fail(f"{path} must be one of {list(options)}, got {_short(v)}")
        return v


def _show(v) -> str:
    """``v`` as JSON text, numbers as the file wrote them where that differs (``-0``)."""
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, list):
        return "[" + ", ".join(_show(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k, ensure_ascii=True)}: {_show(x)}" for k, x in v.items()) + "}"
    return json.dumps(v, ensure_ascii=True, default=str)


def _short(v) -> str:
    s = _show(v)
    return s if len(s) <= 60 else s[:57] + "..."


# ---------------------------------------------------------------- §3.2 / §3.4 validation


def _binary64(v) -> float:
    """The binary64 value of a number field (§3.3); an int beyond binary64 (only in a hand-built
    dict, the parser rejects it) becomes an infinity, which every value rule rejects."""
    try:
        return float(v)
    except OverflowError:
        return float("inf") if v > 0 else float("-inf")


def validate_header_fields(m: dict) -> None:
    """§3.2, in order."""
    if m.get("format", _MISSING) != FORMAT or not isinstance(m.get("format"), str):
        raise SteermapError(ErrorCode.UNSUPPORTED_FORMAT, f'format must be "steermap", got {_short(m.get("format"))}')
    version = m.get("format_version", _MISSING)
    if not isinstance(version, str) or _VERSION_RE.fullmatch(version) is None:
        raise SteermapError(
            ErrorCode.INVALID_MANIFEST,
            f"format_version must be a string MAJOR.MINOR, got {_short(version) if version is not _MISSING else 'nothing'}",
        )
    major = version.split(".")[0]
    if major != "1":
        raise SteermapError(ErrorCode.UNSUPPORTED_VERSION, f"major version {major} is not supported")
    req = m.get("requires", _MISSING)
    if not isinstance(req, list) or not all(isinstance(r, str) for r in req):
        raise SteermapError(ErrorCode.INVALID_MANIFEST, "requires must be an array of strings")
    for r in req:
        if r not in KNOWN_FEATURES:
            raise SteermapError(ErrorCode.UNSUPPORTED_FEATURE, f"required feature {r!r} is unknown")


def validate_body(m: dict, limits: Limits = Limits()) -> None:
    """§3.4: all type/presence rules, then all limits, then all value rules (table order)."""
    f = _Fields(m)
    # --- types / presence (invalid_manifest)
    target = f.obj(m, "target", "target")
    f.field(target, "policy_id", "target.policy_id", is_string, "a non-empty string")
    f.field(target, "policy_type", "target.policy_type", is_string, "a non-empty string")
    f.field(target, "hook", "target.hook", is_string, "a non-empty string")
    f.field(target, "layer", "target.layer", lambda v: v is None or is_integer(v), "an integer or null", required=False)
    d = f.field(target, "hidden_size", "target.hidden_size", is_uint, "a uint")
    M = f.field(target, "num_steps", "target.num_steps", is_uint, "a uint")
    tokens = f.field(
        target,
        "tokens",
        "target.tokens",
        lambda v: isinstance(v, list) and all(is_uint(t) for t in v),
        "an array of uint",
    )
    f.enum(target, "activation_dtype", "target.activation_dtype", ACTIVATION_DTYPES)
    feature = f.obj(m, "feature", "feature")
    f.field(feature, "name", "feature.name", is_string, "a non-empty string")
    f.field(feature, "definition", "feature.definition", is_string, "a non-empty string", required=False)
    tau = f.field(feature, "tau", "feature.tau", is_number, "a number")
    q_low = f.field(feature, "q_low", "feature.q_low", is_number, "a number")
    q_high = f.field(feature, "q_high", "feature.q_high", is_number, "a number")
    f.enum(feature, "direction", "feature.direction", DIRECTIONS)
    method = f.enum(m, "method", "method", METHODS)
    alpha = f.field(m, "alpha", "alpha", is_number, "a number")
    gate = f.obj(m, "gate", "gate")
    f.enum(gate, "kind", "gate.kind", GATE_KINDS)
    f.enum(gate, "calibration", "gate.calibration", CALIBRATIONS)
    threshold = f.field(gate, "threshold", "gate.threshold", is_number, "a number")
    f.enum(gate, "aggregation", "gate.aggregation", AGGREGATIONS)
    plan = target_samples = None
    if method == "dimas":
        mp = f.obj(m, "map", "map")
        plan = f.enum(mp, "plan", "map.plan", PLANS)
        target_samples = f.field(mp, "target_samples", "map.target_samples", is_bool, "a bool")
    f.obj(m, "provenance", "provenance")

    # --- limits (limit_exceeded)
    def over(msg: str) -> SteermapError:
        return SteermapError(ErrorCode.LIMIT_EXCEEDED, msg)

    if d > limits.max_hidden_size:
        raise over(f"target.hidden_size {d} exceeds max_hidden_size {limits.max_hidden_size}")
    if limits.max_num_steps < M:
        raise over(f"target.num_steps {M} exceeds max_num_steps {limits.max_num_steps}")
    if len(tokens) > limits.max_tokens:
        raise over(f"{len(tokens)} tokens exceed max_tokens {limits.max_tokens}")
    if any(t >= limits.max_token_index for t in tokens):
        raise over(f"a token index is >= max_token_index {limits.max_token_index}")

    # --- values (invalid_value); number fields are evaluated as binary64 (§3.3), uints exactly
    def bad(msg: str) -> SteermapError:
        return SteermapError(ErrorCode.INVALID_VALUE, msg)

    tau, q_low, q_high, alpha, threshold = (_binary64(x) for x in (tau, q_low, q_high, alpha, threshold))

    if d < 1:
        raise bad("target.hidden_size must be >= 1")
    if M < 1:
        raise bad("target.num_steps must be >= 1")
    if len(tokens) == 0:
        raise bad("target.tokens must not be empty")
    if any(b <= a for a, b in zip(tokens, tokens[1:])):
        raise bad("target.tokens must be strictly increasing")
    if not (0 < tau <= 0.5):
        raise bad(f"feature.tau must satisfy 0 < tau <= 0.5, got {tau!r}")
    if not (q_low <= q_high):
        raise bad(f"feature.q_low {q_low!r} > feature.q_high {q_high!r}")
    if not (0 <= alpha <= 1):
        raise bad(f"alpha must be in [0, 1], got {alpha!r}")
    if not (0 < threshold < 1):
        raise bad(f"gate.threshold must satisfy 0 < t < 1, got {threshold!r}")
    if method == "dimas" and plan != "none" and target_samples is not True:
        raise bad(f"map.plan {plan!r} requires map.target_samples = true")


def validate_manifest(m: dict, limits: Limits = Limits()) -> None:
    """All of §3.2 then §3.4 on a parsed manifest object."""
    if not isinstance(m, dict):
        raise SteermapError(ErrorCode.INVALID_MANIFEST, "manifest is not a JSON object")
    validate_header_fields(m)
    validate_body(m, limits)


# ---------------------------------------------------------------- §9 canonical form


def to_jsonable(value):
    """Normalise numpy scalars/arrays and tuples to plain JSON types (keeps key order)."""
    if isinstance(value, dict):
        return {k: to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    return value


#: the *number* fields of §3.4, written as binary64 values even when given as integers (§9.1)
NUMBER_FIELDS = (
    ("feature", "tau"),
    ("feature", "q_low"),
    ("feature", "q_high"),
    (None, "alpha"),
    ("gate", "threshold"),
)


def _numbers_as_floats(manifest):
    """A copy of ``manifest`` whose §3.4 number fields given as Python ints are floats (§9.1)."""
    if not isinstance(manifest, dict):
        return manifest
    out = dict(manifest)
    for parent, key in NUMBER_FIELDS:
        holder = out if parent is None else out.get(parent)
        if isinstance(holder, dict) and type(holder.get(key)) is int:
            if parent is not None:
                holder = out[parent] = dict(holder)
            try:
                holder[key] = float(holder[key])
            except OverflowError:
                pass  # left as is: not a valid manifest anyway
    return out


def canonical_manifest_json(manifest: dict) -> str:
    """Canonical JSON (§9.1): compact, keys sorted by code point, no NaN/Infinity, number fields
    as binary64 (``repr`` form), ``ensure_ascii=False`` escaping."""
    try:
        return json.dumps(
            _numbers_as_floats(to_jsonable(manifest)),
            sort_keys=True,
            separators=(",", ":"),
            ensure_ascii=False,
            allow_nan=False,
        )
    except (ValueError, TypeError) as e:
        raise SteermapError(ErrorCode.INVALID_MANIFEST, f"manifest cannot be serialised: {e}") from None


# ---------------------------------------------------------------- convenience accessors


def step_count(m: dict) -> int:
    return m["target"]["num_steps"]


def has_half_precision(m: dict) -> bool:
    return "half-precision" in m.get("requires", [])
