"""The paper demo (``python examples/paper_demo/run.py --quick``): every stage produces valid output.

Reduced version of the README's main job: the shipped checkpoint, few episodes, sweep (0, 0.5, 1).
Checks the recorded LeRobotDataset, the 12 artifacts (reference reader, Rust CLI ``validate --deep``,
wasm in Node), native-vs-reference agreement on every steered call, the report and its plots.
"""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pytest

from helpers.skip_policy import require

os.environ.setdefault("MUJOCO_GL", "egl")
torch = require("torch", "lerobot", "mujoco", "matplotlib")

from paper_demo import pipeline, stages  # noqa: E402 - examples/ is on sys.path (conftest.py)
from paper_demo.policy import CHECKPOINT  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """The quick pipeline; also keeps every condition's per-episode feature values (``run[2]``).

    ``pipeline.condition_row`` is the one place each steered condition meets the baseline; a
    wrapper records what it compares: {(feature, method, direction, alpha): (steered, baseline)}."""
    from steermap_export.lerobot.evaluate import episode_values

    if stages.steermap_cli() is None:
        pytest.fail("the steermap CLI is not built (scripts/setup.sh or cargo build --release)")
    if not (CHECKPOINT / "model.safetensors").exists():
        pytest.fail(f"the shipped checkpoint is missing at {CHECKPOINT}")
    out = tmp_path_factory.mktemp("paper_demo") / "out"
    values = {}
    orig = pipeline.condition_row

    def recording_row(base, feature, direction, method, alpha, eps, layer):
        values[(feature, method, direction, alpha)] = (episode_values(eps, feature), base.values[feature].copy())
        return orig(base, feature, direction, method, alpha, eps, layer)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pipeline, "condition_row", recording_row)
        res = pipeline.run(out, quick=True, sweep_alphas=(0.0, 0.5, 1.0))
    return out, res, values


def test_checkpoint_is_small_and_complete():
    files = {p.name for p in CHECKPOINT.iterdir()}
    assert {
        "config.json",
        "model.safetensors",
        "policy_preprocessor.json",
        "policy_postprocessor.json",
        "training.json",
    } <= files
    assert (CHECKPOINT / "vlm" / "tokenizer.json").exists()
    size = sum(p.stat().st_size for p in CHECKPOINT.rglob("*") if p.is_file())
    assert size < 8 * 2**20, size


def test_baseline_recording_is_a_lerobot_dataset(run):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out, res, _ = run
    ds = LeRobotDataset("local/steermap_rollouts", root=out / "rollouts")
    assert ds.num_episodes == res["n_fit_episodes"] == 2 * 3
    assert "steermap.activations.layer_" in " ".join(ds.features)
    meta = json.loads((out / "rollouts" / "meta" / "steermap.json").read_text())
    assert meta["policy_type"] == "smolvla" and meta["num_steps"] == 10


def test_every_artifact_fits_and_validates_natively_and_in_wasm(run):
    from steermap_export.reference import read_file

    out, res, _ = run
    arts = sorted((out / "artifacts").glob("*.steer.safetensors"))
    assert len(arts) == 12
    for p in arts:
        man = read_file(p).manifest
        assert man["feature"]["name"] in stages.FEATURES
        assert res["validate_native"][p.name]["ok"], res["validate_native"][p.name]
        # node or wasm/pkg missing reads as not ok: a failure, not a skipped check
        assert res["validate_wasm"][p.name]["ok"], res["validate_wasm"][p.name]


def test_native_runtime_agrees_with_reference_on_every_steered_call(run):
    _, res, _ = run
    ag = res["agreement"]
    assert len(ag) == 12 + 4  # every artifact at 0.5, the DiMaS ones at 1.0
    assert all(a["calls"] > 0 for a in ag.values())
    assert sum(a["calls_with_steering"] for a in ag.values()) > 0
    for name, a in ag.items():
        assert a["agree"], (name, a)


def test_report_table_plots_and_sweep(run):
    out, res, _ = run
    assert len(res["rows"]) == 12
    for r in res["rows"]:
        assert 0.0 <= r["success_rate"] <= 1.0 and math.isfinite(r["mean"])
        assert r["p_value"] is None or 0.0 <= r["p_value"] <= 1.0
    assert set(res["sweep"]) == {f"{f}|{d}" for f in stages.FEATURES for d in stages.DIRECTIONS}
    assert all([p["alpha"] for p in pts] == [0.0, 0.5, 1.0] for pts in res["sweep"].values())
    rep = (out / "report.md").read_text()
    lines = rep.splitlines()
    for f in stages.FEATURES:
        for m in stages.METHODS:
            for d in stages.DIRECTIONS:
                assert sum(ln.startswith(f"| {f} | {m} | {d} | 0.5 |") for ln in lines) == 1, (f, m, d)
    assert "Verdict" in rep and "How this differs from the paper" in rep
    for png in ("speed.png", "z-displacement.png", "alpha-sweep.png"):
        assert (out / png).read_bytes()[:8] == PNG_MAGIC
        assert png in rep
    assert json.loads((out / "results.json").read_text())["quick"] is True


def test_every_steered_condition_changes_episodes_and_its_gate_fires(run):
    """An effect, not a range: each artifact at each alpha > 0 changes the per-episode feature values
    of the paired held-out episodes (same init states, same noise as the baseline), and its gate
    fired on some steps; at alpha 0 the sweep reuses the baseline itself."""
    _, res, values = run
    steered = {k: v for k, v in values.items() if k[3] > 0}
    assert len(steered) == 12 + 4  # every artifact at 0.5, the DiMaS ones at 1.0
    for key, (v, base) in steered.items():
        assert v.shape == base.shape == (res["n_eval_episodes"],), key
        assert not np.array_equal(v, base), f"{key}: steering left every episode's feature unchanged"
    for r in res["rows"]:
        assert r["gate_fire_rate"] is not None and r["gate_fire_rate"] > 0, (r["feature"], r["method"], r["direction"])
    for key, (v, base) in values.items():
        if key[3] == 0.0:
            assert np.array_equal(v, base), key
