"""Shared helpers for the exporter tests (test_fit*, test_legacy*, test_cli*): small data, tails."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from steermap_export.data import make_synthetic
from steermap_export.data.features import speed

ARTIFACTS_ENV = "STEERMAP_EXPORT_ARTIFACTS_DIR"


def small_data(seed: int = 0, **kw):
    args = dict(d=8, num_steps=2, episodes_per_task=5, frames=12, seed=seed)
    args.update(kw)
    return make_synthetic(**args)


def train_tails(data, tau=0.25, rule="lt"):
    """Recompute the training tails the way the paper's code does (successful episodes)."""
    rows = np.flatnonzero(data.episode_successful())
    phi = speed(data.action)[rows]
    ql, qh = np.quantile(phi, tau), np.quantile(phi, 1 - tau)
    low = np.flatnonzero(phi <= ql if rule == "le" else phi < ql)
    high = np.flatnonzero(phi > qh)
    return rows, phi, ql, qh, low, high


def save_artifact(name: str, artifact) -> None:
    """Also write the artifact to $STEERMAP_EXPORT_ARTIFACTS_DIR (cross-checks against the Rust CLI)."""
    d = os.environ.get(ARTIFACTS_ENV)
    if not d:
        return
    from steermap_export.fit import write_artifact

    Path(d).mkdir(parents=True, exist_ok=True)
    write_artifact(Path(d) / f"{name}.steer.safetensors", artifact)
