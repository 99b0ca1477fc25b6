"""Test-only: synthetic artifacts that fit a given policy (moved out of ``steermap_export.lerobot``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from steermap_export.lerobot.adapters import PolicyAdapter, get_adapter


def write_always_on_artifact(
    path: str | Path,
    policy,
    layer: int = -2,
    method: str = "dimas",
    shift: float = 3.0,
    tokens: list[int] | None = None,
    aggregation: str | None = None,
    n_source: int = 8,
    seed: int = 0,
    adapter: PolicyAdapter | None = None,
    created_at: str = "2026-01-01T00:00:00Z",
    target: np.ndarray | None = None,
) -> Path:
    """An artifact whose gate always fires (w = 0, b = 1, no calibration).

    ``dimas``: random source rows, images = source + ``shift`` (every coordinate);
    ``mean-difference``: shift vector of ``shift``. Enough to check that steering
    reaches the real residual stream; not a fitted artifact.

    ``target`` (dimas only, shape (d,)): every image is this vector, so at alpha 1 every steered
    token's hidden state becomes exactly ``target`` (a constructed, known effect).
    """
    from steermap_export.reference import Artifact, builder, write_file

    adapter = adapter or get_adapter(policy)
    d = adapter.hidden_size(policy)
    M = adapter.num_steps(policy)
    i = adapter.resolve_layer(policy, layer)
    tokens = tokens if tokens is not None else adapter.default_tokens(policy)
    man = builder.new_manifest(
        policy_id="local/tiny",
        policy_type=adapter.policy_type,
        hook=adapter.hook_path(policy, i),
        layer=layer,
        hidden_size=d,
        num_steps=M,
        tokens=tokens,
        feature_name="speed",
        tau=0.25,
        q_low=0.1,
        q_high=0.3,
        direction="decrease",
        method=method,
        alpha=0.5,
        calibration="none",
        aggregation=aggregation or adapter.default_aggregation,
        created_at=created_at,
    )
    rng = np.random.default_rng(seed)
    tensors: dict = {}
    for m in range(M):
        tensors |= builder.gate_tensors(m, np.zeros(d), [1.0])
        if method == "dimas":
            src = rng.standard_normal((n_source, d)).astype(np.float32)
            images = (
                src + np.float32(shift) if target is None else np.tile(np.asarray(target, np.float32), (n_source, 1))
            )
            tensors |= builder.dimas_tensors(m, src, images)
        elif method == "mean-difference":
            tensors[f"steps.{m}.shift"] = np.full(d, shift, dtype=np.float32)
        else:
            raise ValueError(method)
    path = Path(path)
    write_file(path, Artifact(man, tensors))
    return path
