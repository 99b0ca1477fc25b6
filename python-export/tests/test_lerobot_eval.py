"""Steered evaluation end to end (stats, t-test, PNG, prompt steering), the CLI, and LeRobot's own rollout."""

from __future__ import annotations

import argparse
import json
import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
torch = pytest.importorskip("torch")
pytest.importorskip("lerobot")
pytest.importorskip("mujoco")
pytest.importorskip("matplotlib")

from helpers.artifacts import write_always_on_artifact  # noqa: E402
from steermap_export.data.features import episode_speed, episode_z_displacement  # noqa: E402
from steermap_export.lerobot.evaluate import PROMPTS, evaluate, paired_p  # noqa: E402
from steermap_export.lerobot.steering import load_steering  # noqa: E402
from steermap_export.lerobot.tiny import build_tiny_smolvla  # noqa: E402
from steermap_export.sim import TabletopEnv, init_state  # noqa: E402

torch.set_num_threads(1)
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def smolvla(tmp_path_factory):
    return build_tiny_smolvla(tmp_path_factory.mktemp("vlm") / "tiny_vlm", seed=0)


def test_feature_definitions():
    a = np.array([[3, 4, 0, 0, 0, 0, 1], [0, 0, -2, 0, 0, 0, 1]], dtype=np.float32)
    assert episode_speed(a) == pytest.approx(3.5) and episode_z_displacement(a) == pytest.approx(2.0)
    base = np.array([1.0, 2.0, 3.0, 4.0])
    assert paired_p(base, base + np.array([0.1, 0.2, 0.1, 0.3])) < 0.05
    assert paired_p(base, base) == 1.0
    assert PROMPTS["slower"] == " Do this slowly." and PROMPTS["higher"] == " Do this at high height."


def test_steered_eval_end_to_end(smolvla, tmp_path):
    policy, pre, post = smolvla
    art = write_always_on_artifact(
        tmp_path / "md.steer.safetensors", policy, layer=-2, method="mean-difference", shift=2.0
    )
    plan = load_steering(policy, art, alpha=1.0)
    env = TabletopEnv("reach", max_episode_steps=10)
    runs = [(env, init_state("reach", i)) for i in range(4)]
    try:
        res = evaluate(
            policy,
            runs,
            tmp_path / "eval",
            feature="speed",
            steering=plan,
            prompts=["slower"],
            preprocessor=pre,
            postprocessor=post,
            progress=False,
        )
    finally:
        env.close()
    out = tmp_path / "eval"
    stats = json.loads((out / "stats.json").read_text())
    names = [c["name"] for c in stats["conditions"]]
    assert names == ["baseline", "steered(alpha=1)", "prompt:slower"]
    base, steered, prompt = stats["conditions"]
    assert base["p_value"] is None and base["n_episodes"] == 4
    assert 0.0 <= steered["p_value"] <= 1.0 and 0.0 <= prompt["p_value"] <= 1.0
    assert steered["delta_mean"] != 0.0 and steered["gate_fire_rate"] == 1.0
    assert 0.0 <= steered["success_rate"] <= 1.0 and prompt["task_suffix"] == " Do this slowly."
    assert (out / "speed.png").read_bytes()[:8] == PNG_MAGIC
    rows = (out / "episodes.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 3 * 4
    log = [json.loads(x) for x in (out / "gate_log.jsonl").read_text().splitlines()]
    assert len(log) == sum(len(ep.frames) for ep in res["episodes"]["steered(alpha=1)"])
    assert all(len(e["fired"]) == policy.config.num_steps and all(e["fired"]) for e in log)
    # same seeds, same noise: the baseline episodes are reproducible
    b = res["episodes"]["baseline"]
    assert [ep.seed for ep in b] == [s for _, s in runs]


def test_cli_record_and_eval(smolvla, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from steermap_export.lerobot import cli

    policy, pre, post = smolvla
    pdir = tmp_path / "pretrained"
    policy.save_pretrained(pdir)
    pre.save_pretrained(pdir)
    post.save_pretrained(pdir)
    common = [
        f"--policy.path={pdir}",
        "--env.type=steermap_sim",
        "--env.task=reach,lift",
        "--eval.n_episodes=2",
        "--env.episode_length=8",
        "--progress=false",
    ]
    assert cli.main(["record", *common, "--record.layers=-2,-1", f"--dataset.root={tmp_path / 'ds'}"]) == 0
    ds = LeRobotDataset("local/steermap_rollouts", root=tmp_path / "ds")
    assert ds.num_episodes == 4 and "steermap.activations.layer_3" in ds.features
    meta = json.loads((tmp_path / "ds" / "meta" / "steermap.json").read_text())
    assert meta["layers"]["2"]["layer"] == -2 and meta["policy_type"] == "smolvla"

    art = write_always_on_artifact(tmp_path / "a.steer.safetensors", policy, layer=-2)
    assert (
        cli.main(
            [
                "eval",
                *common,
                f"--steer.artifact={art}",
                "--steer.alpha=0.5",
                "--eval.prompts=faster",
                f"--output_dir={tmp_path / 'ev'}",
            ]
        )
        == 0
    )
    stats = json.loads((tmp_path / "ev" / "stats.json").read_text())
    assert [c["name"] for c in stats["conditions"]] == ["baseline", "steered(alpha=0.5)", "prompt:faster"]
    assert stats["steering"]["alpha"] == 0.5 and (tmp_path / "ev" / "speed.png").exists()

    # the lead wires these into the main CLI through register()
    parser = argparse.ArgumentParser()
    cli.register(parser.add_subparsers(dest="cmd"))
    args = parser.parse_args(["eval", "--policy.path=x", "--output_dir=o", "--steer.alpha=0.3"])
    assert args.func is cli.cmd_eval and args.steer_alpha == 0.3 and args.env_type == "steermap_sim"


def test_lerobot_eval_rollout_runs_steered_on_the_plugin_env(smolvla, tmp_path):
    """LeRobot's own evaluation rollout, on the steermap_sim env plugin, with steering hooks on."""
    from lerobot.envs.factory import make_env, make_env_config, make_env_pre_post_processors
    from lerobot.scripts.lerobot_eval import rollout

    from steermap_export.lerobot import ExpertHooks

    policy, pre, post = smolvla
    cfg = make_env_config("steermap_sim", task="lift", episode_length=6)
    venv = make_env(cfg, n_envs=1)["steermap_sim"][0]
    env_pre, env_post = make_env_pre_post_processors(cfg, policy.config)
    art = write_always_on_artifact(tmp_path / "a.steer.safetensors", policy, layer=-1, method="mean-difference")
    try:
        torch.manual_seed(0)
        base = rollout(venv, policy, env_pre, env_post, pre, post, seeds=[7])
        with ExpertHooks(policy) as hooks:
            load_steering(policy, art, alpha=1.0).install(hooks)
            torch.manual_seed(0)
            steered = rollout(venv, policy, env_pre, env_post, pre, post, seeds=[7])
            assert hooks.chunk_index >= 1
    finally:
        venv.close()
    assert base["action"].shape == steered["action"].shape == (1, 6, 7)
    assert not torch.allclose(base["action"], steered["action"])
