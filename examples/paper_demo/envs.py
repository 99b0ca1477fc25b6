"""The demo's observation: the shipped ``steermap_sim`` task with the object positions in the state.

To make a 1 M-parameter policy trainable in minutes on 2 CPU cores, the demo's policy
also gets the cube and pad positions in ``observation.state`` (privileged state, as many sim
benchmarks do). The image is still observed. State (14 values): end-effector xyz, 3 zeros
(axis-angle), the two finger positions (the env's ``agent_pos``), then cube xyz, pad xy and a
grasped flag.

``DemoEnv(task, privileged=False)`` is the image-only observation (``train --observation
image-only``, ``results/image-only.md``): the state is the env's own 8-value ``agent_pos``
(proprioception only), so the cube and the pad can only be seen in the image.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from steermap_export.sim.env import STATE_DIM, TabletopEnv, init_state

DEMO_STATE_DIM = STATE_DIM + 6
#: the ``--observation`` modes of :mod:`.train`: the state dimension of each
OBSERVATIONS = {"privileged": DEMO_STATE_DIM, "image-only": STATE_DIM}
TASKS = ("lift", "place")  # the demo's tasks (both lift the cube; place also carries it)
N_TRAIN_INIT = 40  # init states 0..39 are for demonstrations and fitting rollouts
#: held-out init states (never in a demonstration or a fitting rollout): 40..64 per task, so
#: a condition has 2 x 25 = 50 paired episodes
HELD_OUT = tuple(range(40, 65))


def privileged_state(env: TabletopEnv) -> np.ndarray:
    return np.concatenate(
        [
            env._agent_pos(),
            env.cube_pos,
            env.pad_pos[:2],
            [1.0 if env._grasped else 0.0],
        ]
    ).astype(np.float32)


def observation_name(privileged: bool) -> str:
    return "privileged" if privileged else "image-only"


def is_privileged(observation: str) -> bool:
    """``"privileged"`` -> True, ``"image-only"`` -> False (anything else: ValueError)."""
    if observation not in OBSERVATIONS:
        raise ValueError(f"unknown observation {observation!r}; known: {list(OBSERVATIONS)}")
    return observation == "privileged"


class DemoEnv(gym.Wrapper):
    """``TabletopEnv`` whose ``agent_pos`` is :func:`privileged_state` (14 values), or with
    ``privileged=False`` the env's own ``agent_pos`` (8 values: no object positions)."""

    def __init__(self, task: str, image_size: int = 64, privileged: bool = True):
        env = TabletopEnv(task, image_size=image_size)
        super().__init__(env)
        self.privileged = bool(privileged)
        dim = DEMO_STATE_DIM if self.privileged else STATE_DIM
        self.observation_space = spaces.Dict(
            {
                "agent_pos": spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32),
                "pixels": env.observation_space["pixels"],
            }
        )
        self.task_description = env.task_description
        self._max_episode_steps = env._max_episode_steps
        self.metadata = env.metadata

    def _fix(self, obs):
        if not self.privileged:  # the env's own proprioception, unchanged
            return obs
        obs = dict(obs)
        obs["agent_pos"] = privileged_state(self.env.unwrapped)
        return obs

    def reset(self, **kw):
        obs, info = self.env.reset(**kw)
        return self._fix(obs), info

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        return self._fix(obs), r, term, trunc, info


def seed_of(task: str, index: int) -> int:
    """Seed of the demo's ``index``-th init state of ``task``: the env's fixed init states
    (:func:`init_state`, 0..49) extended past 49 by the same formula (1000 per task), so
    per-task seeds stay disjoint for every index below 1000."""
    if 0 <= index < 50:
        return init_state(task, index)
    if not 50 <= index < 1000:
        raise ValueError(f"init-state index {index} outside [0, 1000)")
    return init_state(task, 0) + index
