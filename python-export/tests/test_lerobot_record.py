"""Recording rollouts as a LeRobotDataset (v3) with activations, and fitting an artifact from it."""

from __future__ import annotations

import os
import subprocess

import numpy as np
import pytest

from helpers.skip_policy import require

os.environ.setdefault("MUJOCO_GL", "egl")
torch = require("torch", "lerobot", "mujoco")

from steermap_export.lerobot import ExpertHooks  # noqa: E402
from steermap_export.lerobot.dataset_io import load_step_data  # noqa: E402
from steermap_export.lerobot.record import activation_key, record  # noqa: E402
from steermap_export.lerobot.rollout import run_episode  # noqa: E402
from steermap_export.lerobot.tiny import build_tiny_smolvla  # noqa: E402
from steermap_export.sim import TabletopEnv, init_state  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def smolvla(tmp_path_factory):
    return build_tiny_smolvla(tmp_path_factory.mktemp("vlm") / "tiny_vlm", seed=0)


@pytest.fixture(scope="module")
def recorded(smolvla, tmp_path_factory):
    policy, pre, post = smolvla
    root = tmp_path_factory.mktemp("rollouts") / "ds"
    envs = {t: TabletopEnv(t, max_episode_steps=20) for t in ("reach", "lift")}
    runs = [(envs[t], init_state(t, i)) for t in envs for i in range(3)]
    try:
        ds, episodes = record(
            policy,
            runs,
            root,
            layers=[-2, -1],
            preprocessor=pre,
            postprocessor=post,
            policy_id="local/tiny_smolvla",
            progress=False,
        )
    finally:
        for e in envs.values():
            e.close()
    return root, ds, episodes


def test_dataset_loads_with_lerobot(smolvla, recorded):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    policy, _, _ = smolvla
    root, _, episodes = recorded
    ds = LeRobotDataset("local/steermap_rollouts", root=root)
    info = ds.meta.info
    version = getattr(info, "codebase_version", None) or info["codebase_version"]
    assert str(version).startswith("v3")
    assert ds.num_episodes == 6 and ds.num_frames == sum(len(e.frames) for e in episodes)
    M, C = policy.config.num_steps, policy.config.chunk_size
    item = ds[7]
    for layer in (2, 3):
        assert tuple(item[activation_key(layer)].shape) == (M, 96)
    assert item["observation.images.image"].shape == (3, 64, 64)
    assert item["action"].shape == (7,) and item["next.success"].dtype == torch.bool
    assert item["task"] in ("reach the red cube", "pick up the red cube")
    tokens = [int(ds[i]["steermap.token"]) for i in range(12)]
    assert tokens == [0, 1, 2, 3, 4] * 2 + [0, 1]  # n_action_steps = 5 actions per chunk
    assert max(tokens) < C
    ep = episodes[0]
    f = ep.frames[3]
    assert np.array_equal(ds[3][activation_key(3)].numpy(), f.activations[3])
    assert np.array_equal(ds[3]["action"].numpy(), f.action)


def test_frame_pairing_reproduces_the_executed_action(smolvla):
    """The stored last-layer activations of a frame's token integrate to exactly that frame's action."""
    from lerobot.policies.common.flow_matching import sample_noise

    policy, pre, post = smolvla
    env = TabletopEnv("reach", max_episode_steps=8)
    try:
        with ExpertHooks(policy, keep_history=True) as hooks:
            hooks.capture(-1)
            ep = run_episode(policy, env, 1234, hooks, preprocessor=pre, postprocessor=post)
    finally:
        env.close()
    M, C, A = policy.config.num_steps, policy.config.chunk_size, policy.config.max_action_dim
    torch.manual_seed(1234)  # run_episode seeds the noise with the episode seed
    noise = sample_noise((1, C, A), "cpu")
    fm = policy.model
    expert_norm = fm.vlm_with_expert.lm_expert.norm
    first_chunk = [fr for fr in ep.frames if fr.chunk == 0]
    assert [fr.token for fr in first_chunk] == list(range(policy.config.n_action_steps))
    with torch.no_grad():
        for fr in first_chunk:
            x = noise[0, fr.token]
            for m in range(M):
                v = fm.action_out_proj(expert_norm(torch.from_numpy(fr.activations[3][m])[None])[0].float())
                x = x + (-1.0 / M) * v
            assert np.allclose(x[:7].numpy(), fr.action, atol=1e-5), fr.token
            # and it is the same row the hooks saw for that chunk
            assert np.array_equal(hooks.history[fr.chunk][3][:, 0, fr.token], fr.activations[3])


@pytest.fixture(scope="module")
def fitted(smolvla, recorded, tmp_path_factory):
    """The recorded dataset -> dataset_io -> steermap_export.fit -> an artifact file."""
    from steermap_export.fit import fit_artifact, write_artifact

    root, ds, _ = recorded
    data = load_step_data(root, layer=-2)
    art = fit_artifact(
        data,
        feature="speed",
        direction="decrease",
        method="dimas",
        solver="emd",
        success_only=False,  # the tiny random policy never succeeds
        min_tail_samples=5,
        gate_cv=2,
        created_at="2026-01-01T00:00:00Z",
    )
    path = tmp_path_factory.mktemp("art") / "speed-down.steer.safetensors"
    write_artifact(path, art)
    return data, path


def test_recorded_dataset_fits_a_valid_artifact(smolvla, recorded, fitted):
    from steermap_export.lerobot.steering import load_steering
    from steermap_export.reference import read_file

    policy, _, _ = smolvla
    root, ds, _ = recorded
    data, path = fitted
    assert data.num_steps == policy.config.num_steps and data.hidden_size == 96
    assert data.num_rows == ds.num_frames and len(np.unique(data.episode_index)) == 6
    assert data.meta["hook"] == "model.vlm_with_expert.lm_expert.layers.2" and data.meta["layer"] == -2
    assert data.meta["policy_type"] == "smolvla" and data.meta["tokens"] == [0, 1, 2, 3, 4]
    with pytest.raises(ValueError, match="not recorded"):
        load_step_data(root, layer=0)
    back = read_file(path)
    assert back.manifest["target"]["hidden_size"] == 96 and back.manifest["target"]["layer"] == -2
    plan = load_steering(policy, path)  # it fits the policy it was recorded from
    assert plan.layer == 2


def test_fitted_artifact_passes_the_rust_validator_and_applies_like_the_reference(fitted, steermap_bin, tmp_path):
    """An artifact fitted from a recorded LeRobotDataset: ``steermap validate --deep`` and ``steermap
    apply`` on its own recorded activations equal the Python reference."""
    from helpers.export import rust_cross_check
    from steermap_export.reference import read_file

    data, path = fitted
    res = subprocess.run([str(steermap_bin), "validate", str(path)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr
    rust_cross_check(steermap_bin, read_file(path), tmp_path, data.hidden)


def test_record_a_steered_run_logs_the_gate(smolvla, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from helpers.artifacts import write_always_on_artifact
    from steermap_export.lerobot.record import steered_key
    from steermap_export.lerobot.steering import load_steering

    policy, pre, post = smolvla
    art = write_always_on_artifact(tmp_path / "on.steer.safetensors", policy, layer=-2, tokens=[0, 1])
    env = TabletopEnv("lift", max_episode_steps=12)
    try:
        record(
            policy,
            [(env, 5)],
            tmp_path / "steered",
            layers=[-2],
            preprocessor=pre,
            postprocessor=post,
            steering=load_steering(policy, art, alpha=0.5),
            progress=False,
        )
    finally:
        env.close()
    ds = LeRobotDataset("local/steermap_rollouts", root=tmp_path / "steered")
    fired = np.stack([ds[i][steered_key(2)].numpy() for i in range(ds.num_frames)])
    tokens = np.array([int(ds[i]["steermap.token"]) for i in range(ds.num_frames)])
    assert fired.shape == (12, policy.config.num_steps)
    assert fired[tokens < 2].all() and not fired[tokens >= 2].any()  # only the artifact's tokens


def test_record_pi05_expert_stack_rollout(tmp_path):
    """Recording on the hand-assembled pi0.5 stand-in (helpers/tiny_pi05.py, not ``PI05Policy``)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from helpers.tiny_pi05 import build_tiny_pi05_policy
    from steermap_export.lerobot.dataset_io import load_step_data

    policy = build_tiny_pi05_policy(hidden=32, layers=3, chunk_size=50, n_action_steps=10)
    env = TabletopEnv("reach", max_episode_steps=12)
    try:
        record(policy, [(env, 1), (env, 2)], tmp_path / "pi", layers=[-2], policy_id="local/tiny_pi05", progress=False)
    finally:
        env.close()
    ds = LeRobotDataset("local/steermap_rollouts", root=tmp_path / "pi")
    assert tuple(ds[0][activation_key(1)].shape) == (10, 32)
    assert [int(ds[i]["steermap.token"]) for i in range(12)] == list(range(10)) + [0, 1]
    data = load_step_data(tmp_path / "pi")
    assert data.meta["policy_type"] == "pi05" and data.meta["tokens"] == list(range(10))
    assert data.meta["hook"] == "model.paligemma_with_expert.gemma_expert.model.layers.1"
