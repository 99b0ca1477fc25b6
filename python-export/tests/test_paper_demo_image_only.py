"""The paper demo's image-only observation (``DemoEnv(privileged=False)``, ``train --observation
image-only``): no object positions in the state, the camera still sees them; the default
(privileged) observation and training arguments are unchanged.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from helpers.skip_policy import require

os.environ.setdefault("MUJOCO_GL", "egl")
require("mujoco", "gymnasium")

from paper_demo import envs  # noqa: E402 - examples/ is on sys.path (conftest.py)
from paper_demo.envs import DEMO_STATE_DIM, DemoEnv, privileged_state, seed_of  # noqa: E402
from steermap_export.sim.env import STATE_DIM  # noqa: E402

SEED = seed_of("place", 3)


def _move_cube(env: DemoEnv, xy) -> None:
    """Put the (resting) cube at ``xy`` in the env's physics state."""
    import mujoco

    base = env.unwrapped
    base.data.qpos[base._cube_qadr : base._cube_qadr + 3] = [xy[0], xy[1], base.CUBE_HALF]
    mujoco.mj_forward(base.model, base.data)


def _pair(privileged: bool):
    """Observations after one idle step from the same init state, the second with the cube moved."""
    idle = np.zeros(7, dtype=np.float32)  # no motion, gripper open
    out = []
    for move in (False, True):
        env = DemoEnv("place", privileged=privileged)
        try:
            env.reset(seed=SEED)
            if move:
                _move_cube(env, (0.12, 0.12))
            obs, *_ = env.step(idle)
            out.append((obs, env.unwrapped.cube_pos))
        finally:
            env.close()
    return out


def test_image_only_state_is_proprioception_only():
    env = DemoEnv("place", privileged=False)
    try:
        obs, _ = env.reset(seed=SEED)
        base = env.unwrapped
        assert env.observation_space["agent_pos"].shape == (STATE_DIM,)
        assert obs["agent_pos"].shape == (STATE_DIM,) == (8,)
        np.testing.assert_array_equal(obs["agent_pos"], base._agent_pos())
        # none of the object values appears in the state (cube xyz, pad xy; 8 values = ee, axis-angle, fingers)
        for v in (*base.cube_pos, *base.pad_pos[:2]):
            assert not np.any(np.isclose(obs["agent_pos"], v, atol=1e-6)), v
    finally:
        env.close()


def test_moving_the_cube_changes_the_image_not_the_image_only_state():
    (a, cube_a), (b, cube_b) = _pair(privileged=False)
    assert np.linalg.norm(cube_a[:2] - cube_b[:2]) > 0.05  # the cube really moved
    np.testing.assert_array_equal(a["agent_pos"], b["agent_pos"])
    diff = np.abs(a["pixels"]["image"].astype(int) - b["pixels"]["image"].astype(int))
    assert diff.max() > 50 and (diff.sum(-1) > 0).sum() >= 4  # the cube is seen somewhere else


def test_the_same_move_changes_the_privileged_state():
    """The check above can fail: under the default observation the same move shows in the state."""
    (a, cube_a), (b, cube_b) = _pair(privileged=True)
    assert not np.array_equal(a["agent_pos"], b["agent_pos"])
    np.testing.assert_allclose(a["agent_pos"][8:11], cube_a, atol=1e-6)
    np.testing.assert_allclose(b["agent_pos"][8:11], cube_b, atol=1e-6)


def test_default_observation_is_the_privileged_one():
    env, priv = DemoEnv("lift"), DemoEnv("lift", privileged=True)
    try:
        assert env.privileged and env.observation_space["agent_pos"].shape == (DEMO_STATE_DIM,) == (14,)
        obs, _ = env.reset(seed=SEED)
        obs_p, _ = priv.reset(seed=SEED)
        np.testing.assert_array_equal(obs["agent_pos"], privileged_state(env.unwrapped))
        np.testing.assert_array_equal(obs["agent_pos"], obs_p["agent_pos"])
        np.testing.assert_array_equal(obs["agent_pos"][:8], env.unwrapped._agent_pos())
        np.testing.assert_array_equal(obs["pixels"]["image"], obs_p["pixels"]["image"])
    finally:
        env.close()
        priv.close()


def test_observation_names():
    assert envs.OBSERVATIONS == {"privileged": 14, "image-only": 8}
    assert envs.is_privileged("privileged") and not envs.is_privileged("image-only")
    with pytest.raises(ValueError, match="unknown observation"):
        envs.is_privileged("pixels")


#: ``train.policy_args`` before the image-only variant existed (the shipped seeds were trained with it)
PRIVILEGED_POLICY_ARGS = [
    "--policy.type=smolvla",
    "--policy.vlm_model_name=VLM",
    "--policy.load_vlm_weights=false",
    "--policy.chunk_size=10",
    "--policy.n_action_steps=5",
    "--policy.num_steps=10",
    "--policy.resize_imgs_with_padding=[64,64]",
    "--policy.num_vlm_layers=4",
    "--policy.max_state_dim=16",
    "--policy.max_action_dim=8",
    "--policy.tokenizer_max_length=24",
    "--policy.train_expert_only=false",
    "--policy.freeze_vision_encoder=true",
]


def test_training_arguments_default_unchanged_and_image_only_trains_vision():
    from paper_demo import train

    assert train.policy_args("VLM") == PRIVILEGED_POLICY_ARGS
    assert train.policy_args("VLM", freeze_vision_encoder=False) == [
        *PRIVILEGED_POLICY_ARGS[:-1],
        "--policy.freeze_vision_encoder=false",
    ]
    default = train.train_args("D", "VLM", "O", 10, 4, 0, 1e-3)
    assert [a for a in default if a.startswith("--policy.freeze")] == ["--policy.freeze_vision_encoder=true"]


def test_shipped_checkpoints_are_privileged():
    from paper_demo.policy import CHECKPOINTS, SEEDS, observation_of

    for seed in SEEDS:
        assert observation_of(CHECKPOINTS / f"seed{seed}") == "privileged"
    for d in CHECKPOINTS.glob("image-only*"):
        assert observation_of(d) == "image-only"
        assert json.loads((d / "config.json").read_text())["freeze_vision_encoder"] is False


def test_image_only_dataset_has_no_object_positions(tmp_path):
    require("lerobot")
    from paper_demo.training_data import collect

    ds, ok = collect(tmp_path / "demos", tasks=("lift",), episodes=1, privileged=False, progress=False)
    assert ok == 1.0
    assert ds.meta.features["observation.state"]["shape"] == (STATE_DIM,)
    env = DemoEnv("lift", privileged=False)
    try:
        obs, _ = env.reset(seed=seed_of("lift", 0))
    finally:
        env.close()
    first = ds[0]["observation.state"].numpy()
    np.testing.assert_array_equal(first, obs["agent_pos"])  # the recorded state is the env's own


def test_curve_tools(tmp_path):
    """``image_only``: checkpoint wall times from a ``lerobot_train`` log; the curve plot."""
    require("matplotlib")
    from paper_demo import image_only

    log = tmp_path / "train.log"
    log.write_text(
        "INFO 2026-12-20 21:57:20 ot_train.py:272 {'batch_size': 32,\n"
        "Training: 10%| 50/500 INFO 2026-12-20 21:58:11 ot_train.py:641 step:100 loss:1.0\n"
        "INFO 2026-12-20 22:03:14 ot_train.py:687 Checkpoint policy after step 500\n"
        "INFO 2026-12-20 22:50:00 ot_train.py:687 Checkpoint policy after step 200\n"
    )
    assert image_only.checkpoint_times(log) == {500: 354.0, 200: 3160.0}
    (tmp_path / "run" / "checkpoints" / "000500" / "pretrained_model").mkdir(parents=True)
    assert image_only.checkpoints(tmp_path / "run") == []  # no weights: not a checkpoint
    (tmp_path / "run" / "checkpoints" / "000500" / "pretrained_model" / "model.safetensors").write_bytes(b"")
    assert [s for s, _ in image_only.checkpoints(tmp_path / "run")] == [500]
    csv_path = tmp_path / "curve.csv"
    csv_path.write_text(
        ",".join(image_only.FIELDS)
        + "\nimage-only,0,500,354,0.1,0.0,0.05,20,1,x\nimage-only,0,1000,700,0.3,0.1,0.2,20,1,y\n"
        + "privileged,1,500,,1.0,0.9,0.95,20,1,z\n"
    )
    png = image_only.plot(csv_path, tmp_path / "curve.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
