"""The offline MuJoCo tabletop: gymnasium API, seeding, scripted success, speed, LeRobot plugin.

(The step time is a benchmark, not a test: ``python-export/benchmarks/sim_step.py``.)"""

from __future__ import annotations

import os

import numpy as np
import pytest

from helpers.skip_policy import require

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported (it picks its GL backend at import)
require("mujoco")
gym = require("gymnasium")

from steermap_export.sim import GYM_IDS, N_INIT_STATES, TASK_NAMES, TabletopEnv, init_state  # noqa: E402


@pytest.fixture
def env():
    e = TabletopEnv("place")
    yield e
    e.close()


def test_spaces_and_observation(env):
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert obs["pixels"]["image"].shape == (64, 64, 3) and obs["pixels"]["image"].dtype == np.uint8
    assert obs["agent_pos"].shape == (8,)
    assert env.action_space.shape == (7,)
    assert info["is_success"] is False and info["task"] == env.task_description
    assert obs["pixels"]["image"].std() > 5  # something is rendered


def test_seeded_initial_states_are_reproducible(env):
    a, _ = env.reset(seed=init_state("place", 3))
    b, _ = env.reset(options={"init_state_id": 3})
    c, _ = env.reset(seed=init_state("place", 4))
    assert np.array_equal(a["agent_pos"], b["agent_pos"]) and np.array_equal(a["pixels"]["image"], b["pixels"]["image"])
    assert not np.array_equal(a["pixels"]["image"], c["pixels"]["image"])
    seeds = {init_state(t, i) for t in TASK_NAMES for i in range(N_INIT_STATES)}
    assert len(seeds) == len(TASK_NAMES) * N_INIT_STATES  # disjoint per task: train/held-out splits
    with pytest.raises(ValueError):
        init_state("place", N_INIT_STATES)


def test_actions_move_the_end_effector(env):
    env.reset(seed=1)
    p0 = env.ee_pos
    env.step(np.array([0, 0, 1, 0, 0, 0, -1], dtype=np.float32))
    assert env.ee_pos[2] - p0[2] == pytest.approx(env.max_delta)
    env.step(np.array([1, 0, 0, 0, 0, 0, -1], dtype=np.float32) * 0.5)
    assert env.ee_pos[0] - p0[0] == pytest.approx(env.max_delta / 2)
    with pytest.raises(ValueError):
        env.step(np.zeros(3))


@pytest.mark.parametrize("task", TASK_NAMES)
def test_scripted_expert_succeeds(task):
    e = TabletopEnv(task)
    try:
        for s in range(3):
            e.reset(seed=init_state(task, s))
            for _ in range(e._max_episode_steps):
                _, r, term, trunc, info = e.step(e.expert_action())
                if term or trunc:
                    break
            assert info["is_success"] and term and r == 1.0, (task, s)
    finally:
        e.close()


def test_slow_expert_is_slower_and_episodes_truncate():
    e = TabletopEnv("reach", max_episode_steps=5)
    try:
        e.reset(seed=0)
        for _ in range(5):
            _, _, term, trunc, _ = e.step(e.expert_action(speed=0.1))
        assert trunc and not term
    finally:
        e.close()


def test_gym_registration():
    assert set(GYM_IDS) == set(TASK_NAMES)
    e = gym.make(GYM_IDS["lift"])
    try:
        obs, _ = e.reset(seed=0)
        assert obs["agent_pos"].shape == (8,)
        assert e.spec.max_episode_steps == TabletopEnv("lift")._max_episode_steps
    finally:
        e.close()


def test_lerobot_env_plugin():
    require("lerobot")
    from lerobot.envs.factory import make_env, make_env_config
    from lerobot.envs.utils import env_to_policy_features, preprocess_observation

    cfg = make_env_config("steermap_sim", task="reach,place", episode_length=7)
    feats = env_to_policy_features(cfg)
    assert feats["observation.images.image"].shape == (3, 64, 64)
    assert feats["observation.state"].shape == (8,) and feats["action"].shape == (7,)
    envs = make_env(cfg, n_envs=1)
    try:
        assert list(envs) == ["steermap_sim"] and sorted(envs["steermap_sim"]) == [0, 1]
        venv = envs["steermap_sim"][1]
        obs, _ = venv.reset(seed=[3])
        o = preprocess_observation(obs)
        assert o["observation.images.image"].shape == (1, 3, 64, 64)
        assert list(venv.call("task_description")) == ["put the red cube on the green pad"]
        assert venv.call("_max_episode_steps")[0] == 7
    finally:
        for v in envs["steermap_sim"].values():
            v.close()
    with pytest.raises(ValueError, match="unknown steermap_sim task"):
        make_env_config("steermap_sim", task="fly")


def test_scripted_demos_dataset(tmp_path):
    require("lerobot")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from steermap_export.sim.demonstrations import collect

    collect(tmp_path / "demos", ["reach", "lift"], episodes=1, progress=False)
    ds = LeRobotDataset("local/steermap_demos", root=tmp_path / "demos")
    assert ds.num_episodes == 2
    ends = [int(ds.meta.episodes[i]["dataset_to_index"]) - 1 for i in range(2)]
    assert all(bool(ds[e]["next.success"]) for e in ends)  # the scripted expert succeeds
    assert ds[0]["action"].shape == (7,) and ds[0]["observation.images.image"].shape == (3, 64, 64)
