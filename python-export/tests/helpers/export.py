"""Shared helpers for the exporter tests (test_fit*, test_legacy*, test_cli*): small data, tails."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from steermap_export.data import make_synthetic
from steermap_export.data.features import speed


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


def rust_cross_check(
    cli: Path, artifact, work: Path, hidden, alpha: float = 0.5, n_rows: int = 40, seed: int = 0
) -> int:
    """The Rust CLI on an exported artifact: ``steermap validate --deep``, then ``steermap apply`` on
    every step, equal to the Python reference (steered sets exactly, values at 1e-5).

    ``hidden``: per step, the activations (rows, d) the artifact was fitted or converted from; the
    inputs are rows of it, perturbed. Returns how many rows were steered over all steps, and fails
    when none was (the comparison would not have exercised the map)."""
    import subprocess

    from safetensors.numpy import load_file, save_file

    from steermap_export.fit import write_artifact
    from steermap_export.reference import Steerer

    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    path = work / "cross.steer.safetensors"
    write_artifact(path, artifact)
    run = lambda *a: subprocess.run([str(cli), *map(str, a)], capture_output=True, text=True, timeout=120)  # noqa: E731
    res = run("validate", "--deep", path)
    assert res.returncode == 0, f"steermap validate --deep: {res.stdout}{res.stderr}"
    steerer = Steerer(artifact)
    man = artifact.manifest
    n_tokens = max(man["target"]["tokens"]) + 1
    rng = np.random.default_rng(seed)
    fired = 0
    for m in range(man["target"]["num_steps"]):
        h = np.asarray(hidden[m], dtype=np.float32)
        rows = rng.integers(0, len(h), size=(n_rows, n_tokens))
        noise = 0.05 * rng.standard_normal((n_rows, n_tokens, h.shape[1]))
        block = np.ascontiguousarray(h[rows] + noise.astype(np.float32))
        src, dst = work / "in.safetensors", work / "out.safetensors"
        save_file({"hidden": block}, str(src))
        res = run("apply", path, "--input", src, "--output", dst, "--step", m, "--alpha", alpha)
        assert res.returncode == 0, f"steermap apply: {res.stderr}"
        out = load_file(str(dst))
        ref = np.empty_like(block)
        mask = np.zeros(block.shape[:2], dtype=np.uint8)
        for c in range(n_rows):
            o, steered = steerer.apply(m, block[c], n_tokens, alpha)
            ref[c] = o
            mask[c, steered] = 1
        np.testing.assert_array_equal(out["steered"], mask, err_msg=f"step {m}: steered sets differ")
        np.testing.assert_allclose(out["hidden"], ref, rtol=1e-5, atol=1e-5, err_msg=f"step {m}")
        fired += int(mask.any(axis=1).sum())
    assert fired > 0, "the gate never fired on the cross-check inputs: nothing was compared"
    return fired
