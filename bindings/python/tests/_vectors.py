"""Helpers of the binding's tests: artifacts and recorded calls from ``spec/vectors`` (a uniquely
named module, so that these tests run together with other suites' conftest modules)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[3]
VECTORS = REPO / "spec" / "vectors"


def vector_cases() -> list[dict]:
    return json.loads((VECTORS / "manifest.json").read_text())["cases"]


def case(cid: str) -> dict:
    return next(c for c in vector_cases() if c["id"] == cid)


def calls_of(cid: str) -> list[dict]:
    msgpack = pytest.importorskip("msgpack")
    return msgpack.unpackb((VECTORS / case(cid)["calls"]).read_bytes(), raw=False)


def artifact_path(cid: str) -> Path:
    return VECTORS / case(cid)["artifact"]


def good_calls(cid: str) -> list[dict]:
    """The calls of a case that succeed, with their blocks as float32 arrays."""
    out = []
    for c in calls_of(cid):
        if "error" in c:
            continue
        c = dict(c)
        c["hidden"] = np.frombuffer(c["hidden"], dtype="<f4").astype(np.float32)
        c["expected"] = np.frombuffer(c["expected"], dtype="<f4").astype(np.float32)
        out.append(c)
    return out


def blocks(cid: str, count: int, seed: int = 0) -> tuple[int, list[np.ndarray]]:
    """(n_tokens, blocks): ``count`` (n_tokens, d) blocks near the case's recorded inputs, so that
    gates fire on some and not on others."""
    import steermap

    d = steermap.read_file(artifact_path(cid)).hidden_size
    calls = good_calls(cid)
    n = max(c["n_tokens"] for c in calls)
    base = [c["hidden"].reshape(c["n_tokens"], d) for c in calls if c["n_tokens"] == n]
    rng = np.random.default_rng(seed)
    out = []
    for i in range(count):
        b = base[i % len(base)]
        out.append((b + rng.normal(scale=0.05 * (1.0 + np.abs(b)), size=b.shape)).astype(np.float32))
    return n, out
