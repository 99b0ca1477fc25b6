"""Cross-implementation checks: artifacts exported by steermap-export are validated and
applied by the Rust CLI, with outputs equal to the Python reference implementation."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from steermap_export.data import make_synthetic
from steermap_export.fit import fit_artifact, write_artifact
from steermap_export.reference import Steerer

CREATED_AT = "2026-01-01T00:00:00Z"


@pytest.fixture
def run_cli(steermap_cli):
    def run(*args) -> subprocess.CompletedProcess:
        return subprocess.run([str(steermap_cli), *map(str, args)], capture_output=True, text=True)

    return run


@pytest.fixture(scope="module")
def data():
    return make_synthetic(d=24, num_steps=3, episodes_per_task=8, frames=20, seed=3)


CONFIGS = [
    dict(method="dimas", solver="emd", direction="decrease", store_plan=True),
    dict(method="dimas", solver="emd", direction="increase", store_plan=True, storage_dtype="f16"),
    dict(method="dimas", solver="sinkhorn", direction="decrease", store_plan=True, storage_dtype="bf16"),
    dict(
        method="dimas", solver="pot-lowrank", direction="increase", store_plan=True, solver_params={"numItermax": 200}
    ),
    dict(method="mean-difference", direction="decrease"),
    dict(method="regression", direction="increase"),
    dict(method="dimas", solver="emd", direction="decrease", aggregation="majority", tokens=[0, 2, 3]),
    dict(method="regression", direction="decrease", aggregation="token-mean", tokens=[1, 2]),
]


@pytest.mark.parametrize("cfg", CONFIGS, ids=lambda c: "-".join(str(v) for v in c.values() if not isinstance(v, dict)))
def test_rust_cli_validates_and_applies_like_the_reference(tmp_path, data, cfg, run_cli):
    cfg = dict(cfg)
    tokens = cfg.pop("tokens", [0])
    art = fit_artifact(
        data,
        feature="speed",
        tokens=tokens,
        created_at=CREATED_AT,
        policy_id="synthetic/test",
        policy_type="synthetic",
        hook="synthetic.layer",
        **cfg,
    )
    path = tmp_path / "a.steer.safetensors"
    write_artifact(path, art)

    res = run_cli("validate", "--deep", path)
    assert res.returncode == 0, res.stderr
    inspected = json.loads(run_cli("inspect", "--json", path).stdout)
    assert inspected["manifest"]["method"] == cfg["method"]
    assert inspected["manifest"]["target"]["tokens"] == tokens

    n_tokens = max(tokens) + 2  # extra unselected tokens must stay untouched
    rng = np.random.default_rng(0)
    for m in range(data.num_steps):
        h = np.asarray(data.hidden[m], dtype=np.float32)
        rows = rng.choice(h.shape[0], size=(40, n_tokens))
        block = np.ascontiguousarray(
            h[rows] + 0.05 * rng.standard_normal((40, n_tokens, h.shape[1])).astype(np.float32)
        )
        for alpha in (0.0, 0.5, 1.0):
            src, dst = tmp_path / "in.safetensors", tmp_path / "out.safetensors"
            save_file({"hidden": block}, str(src))
            res = run_cli("apply", path, "--input", src, "--output", dst, "--step", m, "--alpha", alpha)
            assert res.returncode == 0, res.stderr
            out = load_file(str(dst))
            steerer = Steerer(art)
            ref = np.empty_like(block)
            ref_mask = np.zeros(block.shape[:2], dtype=np.uint8)
            for c in range(block.shape[0]):
                o, steered = steerer.apply(m, block[c], n_tokens, alpha)
                ref[c] = o
                ref_mask[c, steered] = 1
            np.testing.assert_array_equal(out["steered"], ref_mask)
            np.testing.assert_allclose(out["hidden"], ref, rtol=1e-5, atol=1e-5)
            if alpha == 0.0:
                np.testing.assert_array_equal(out["hidden"], block)
            unselected = [p for p in range(n_tokens) if p not in tokens]
            np.testing.assert_array_equal(out["hidden"][:, unselected], block[:, unselected])
        assert ref_mask.any(), "the gate never fired: the test would not exercise the map"


def test_rust_cli_rejects_a_corrupted_export_with_the_spec_code(tmp_path, data, run_cli):
    art = fit_artifact(
        data, feature="speed", method="mean-difference", direction="decrease", created_at=CREATED_AT, tokens=[0]
    )
    path = tmp_path / "a.steer.safetensors"
    write_artifact(path, art)
    raw = bytearray(path.read_bytes())
    (tmp_path / "cut.steer.safetensors").write_bytes(bytes(raw[: len(raw) - 3]))
    res = run_cli("validate", tmp_path / "cut.steer.safetensors")
    assert res.returncode == 1
    assert "error[invalid_offsets]" in res.stderr
