"""Steered evaluation end to end (stats, t-test, PNG, prompt steering), the CLI, and LeRobot's own rollout."""

from __future__ import annotations

import argparse
import json
import os

import numpy as np
import pytest

from helpers.skip_policy import require

os.environ.setdefault("MUJOCO_GL", "egl")
torch = require("torch", "lerobot", "mujoco", "matplotlib")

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


def _upward_velocity_target(policy):
    """A last-layer hidden state whose velocity pushes the end effector up, and that velocity.

    The SmolVLA adapter steers layer -1 just before the expert's final norm; the velocity is
    ``action_out_proj(norm(h))``. With every chunk token replaced by ``y`` at every denoising step,
    the velocity is one constant ``c = action_out_proj(norm(y))`` and the Euler integral
    (``x <- x - v / M``, M steps, from noise) ends at ``noise - c``: every executed action is
    N(0, 1) noise minus ``c`` (identity normalisation stats). ``y`` ∝ −(norm weight ⊙ W[dz]) makes
    ``c_z`` as negative as the norm allows."""
    model = policy.model
    norm = model.vlm_with_expert.lm_expert.norm
    w_z = model.action_out_proj.weight[2].detach()
    y = -(norm.weight.detach() * w_z)
    y = y / y.norm() * 10.0
    with torch.no_grad():
        c = model.action_out_proj(norm(y[None, None, :].float()))[0, 0].numpy().astype(np.float64)
    return y.numpy(), c


def test_steered_eval_moves_speed_the_constructed_way(smolvla, tmp_path):
    """Effect, not range: an artifact built to add a constant upward velocity makes every episode faster,
    every executed action is noise - c (mean dz = -c_z), and the reported p-value is the paired t-test
    of the per-episode values (recomputed here with scipy)."""
    from scipy import stats as sps

    from steermap_export.lerobot.adapters import get_adapter

    policy, pre, post = smolvla
    y, c = _upward_velocity_target(policy)
    assert c[2] < -2.0, c  # a velocity far outside the noise's scale (|N(0, 1)| ~ 1)
    chunk = get_adapter(policy).chunk_size(policy)
    art = write_always_on_artifact(
        tmp_path / "up.steer.safetensors", policy, layer=-1, tokens=list(range(chunk)), n_source=1, target=y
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
    names = [x["name"] for x in stats["conditions"]]
    assert names == ["baseline", "steered(alpha=1)", "prompt:slower"]
    base_s, steered_s, prompt_s = stats["conditions"]
    eps = res["episodes"]
    base_v = np.array([episode_speed(e.actions) for e in eps["baseline"]])
    steer_v = np.array([episode_speed(e.actions) for e in eps["steered(alpha=1)"]])
    prompt_v = np.array([episode_speed(e.actions) for e in eps["prompt:slower"]])
    # the constructed effect: executed actions are noise - c, frame by frame
    a = np.concatenate([e.actions for e in eps["steered(alpha=1)"]]).astype(np.float64)
    n = len(a)
    assert n == 4 * 10
    noise = a[:, :7] + c[:7]
    assert abs(noise.mean(0)).max() < 5 / np.sqrt(n), noise.mean(0)  # N(0, 1): within 5 sigma of 0
    assert noise.std(0).min() > 0.5 and noise.std(0).max() < 1.6, noise.std(0)
    assert (steer_v > base_v).all(), (base_v, steer_v)  # every paired episode is faster
    assert steered_s["delta_mean"] == pytest.approx(steer_v.mean() - base_v.mean(), rel=1e-9)
    # the p-values are the paired t-test on these per-episode values
    assert base_s["p_value"] is None and base_s["n_episodes"] == 4
    assert steered_s["p_value"] == pytest.approx(sps.ttest_rel(steer_v, base_v).pvalue, rel=1e-9)
    assert steered_s["p_value"] < 0.01
    assert prompt_s["p_value"] == pytest.approx(sps.ttest_rel(prompt_v, base_v).pvalue, rel=1e-9)
    assert steered_s["gate_fire_rate"] == 1.0 and prompt_s["task_suffix"] == " Do this slowly."
    assert (out / "speed.png").read_bytes()[:8] == PNG_MAGIC
    rows = (out / "episodes.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 3 * 4
    log = [json.loads(x) for x in (out / "gate_log.jsonl").read_text().splitlines()]
    assert len(log) == sum(len(ep.frames) for ep in eps["steered(alpha=1)"])
    assert all(len(e["fired"]) == policy.config.num_steps and all(e["fired"]) for e in log)
    # same seeds, same noise: the baseline episodes are reproducible
    assert [ep.seed for ep in eps["baseline"]] == [s for _, s in runs]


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
