"""The last stage of every fit (and of the legacy converter): manifest, artifact, self-check, write.

:func:`finalize` builds the manifest from the resolved target binding, the storage options and
the method's fields, then round-trips the artifact through the reference reader (and §4.4 deep
validation when a plan is stored), so nothing invalid leaves the exporter.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .._util import json_safe
from ..reference import Artifact, builder, decode, encode, read_file, validate_deep, write_file
from .config import StorageConfig

__all__ = ["ResolvedTarget", "finalize", "write_artifact"]


@dataclass(frozen=True)
class ResolvedTarget:
    """A :class:`~steermap_export.fit.config.TargetBinding` with every default filled in."""

    policy_id: str
    policy_type: str
    hook: str
    layer: int | None
    tokens: list
    aggregation: str
    activation_dtype: str


def finalize(
    tensors: dict, *, target: ResolvedTarget, storage: StorageConfig, provenance: dict, deep: bool, **fields
) -> Artifact:
    """The checked artifact: ``fields`` are the method's manifest fields (see ``builder.new_manifest``)."""
    man = builder.new_manifest(
        policy_id=target.policy_id,
        policy_type=target.policy_type,
        hook=target.hook,
        tokens=target.tokens,
        aggregation=target.aggregation,
        target_samples=bool(storage.store_targets),
        activation_dtype=target.activation_dtype,
        layer=target.layer,
        half_precision=storage.dtype != "f32",
        created_at=storage.created_at,
        provenance=json_safe(provenance),
        **fields,
    )
    art = Artifact(man, tensors)
    out = decode(encode(art))  # the reader's own checks
    if deep:
        validate_deep(out)
    return art


def write_artifact(path, artifact, *, deep: bool | None = None):
    """Atomically write ``artifact``, read it back, decode and (when a plan is stored) deep-validate.

    Returns the decoded artifact. Nothing is left at ``path`` if writing fails.
    """
    path = Path(path)
    if path.parent and not path.parent.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
    write_file(path, artifact)
    back = read_file(path)
    if deep is None:
        deep = back.manifest.get("method") == "dimas" and back.manifest.get("map", {}).get("plan", "none") != "none"
    if deep:
        validate_deep(back)
    return back
