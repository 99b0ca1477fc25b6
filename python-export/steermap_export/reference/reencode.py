"""Re-encoding (spec §9.2): read a file and write the canonical artifact it holds.

A re-encode keeps the manifest's known fields (§3.2, §3.4; absent or null optional fields
omitted, ``map`` only for ``dimas``), ``provenance`` whole, and the tensors §4.1 lists as present
for the manifest; it drops unknown fields and unknown tensors. Numbers follow §9.1: integers in
[-2^63, 2^64) stay integers, every other number is written as its binary64 ``repr``. The result
is byte-identical to the Rust core's ``Artifact::from_bytes(..)?.to_bytes()`` (and the wasm
``Artifact.toBytes()``), which ``tests/cross/test_reencode.py`` checks over every valid vector.
"""

from __future__ import annotations

from .artifact import Artifact
from .codec import decode, encode
from .limits import Limits
from .tensors import required_tensors

_I64_MIN = -(1 << 63)
_U64_LIMIT = 1 << 64

_KNOWN = {
    "target": ("policy_id", "policy_type", "hook", "layer", "hidden_size", "num_steps", "tokens", "activation_dtype"),
    "feature": ("name", "definition", "tau", "q_low", "q_high", "direction"),
    "gate": ("kind", "calibration", "threshold", "aggregation"),
    "map": ("plan", "target_samples"),
}
_TOP = ("format", "format_version", "requires", "target", "feature", "method", "alpha", "gate", "map", "provenance")


def _free_form(v):
    """Provenance values: integers outside [-2^63, 2^64) become binary64 (§9.1)."""
    if isinstance(v, dict):
        return {k: _free_form(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_free_form(x) for x in v]
    if type(v) is int and not (_I64_MIN <= v < _U64_LIMIT):
        return float(v)
    return v


def canonical_manifest(m: dict) -> dict:
    """The known fields of a valid manifest, plus provenance (§9.2)."""
    out = {}
    for key in _TOP:
        if key not in m:
            continue
        if key == "map" and m["method"] != "dimas":
            continue
        v = m[key]
        if key in _KNOWN:
            v = {k: v[k] for k in _KNOWN[key] if k in v and v[k] is not None}
        elif key == "provenance":
            v = _free_form(v)
        out[key] = v
    return out


def canonical_artifact(a: Artifact) -> Artifact:
    """The artifact a re-encode writes: known fields, provenance, the §4.1 tensors (§9.2)."""
    m = a.manifest
    names = [r.name for step in range(m["target"]["num_steps"]) for r in required_tensors(m, step)]
    return Artifact(canonical_manifest(m), {n: a.tensors[n] for n in names})


def reencode(data: bytes, limits: Limits = Limits()) -> bytes:
    """Decode ``data`` (full §2–§4 validation) and write the canonical artifact (§9.2)."""
    return encode(canonical_artifact(decode(data, limits)), limits)
