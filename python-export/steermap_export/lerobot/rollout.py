"""Running a LeRobot policy in a gymnasium env with the expert hooks on.

The loop follows ``lerobot.scripts.lerobot_eval.rollout`` (same observation
conversion ``preprocess_observation``, task from ``env.call("task_description")``,
env pre/post processors, policy pre/post processors, ``policy.select_action`` under
``torch.inference_mode``), for one environment at a time so that every executed
action can be paired with the token that produced it:

* a new chunk was sampled during this ``select_action`` iff ``hooks.chunk_index``
  advanced; the action is then the chunk's first, otherwise the next one in the
  policy's queue;
* the token is ``adapter.action_token(policy, k)`` for the k-th action of the chunk.

Seeds: ``env.reset(seed=seed)`` fixes the initial state and ``torch.manual_seed(seed)``
the flow-matching noise, so a baseline and a steered run of the same seed start from
the same state and draw the same noise.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from .hooks import ExpertHooks


@dataclass
class Frame:
    observation: dict[str, np.ndarray]  # raw env observation (before the action)
    action: np.ndarray
    reward: float
    success: bool
    done: bool
    chunk: int
    token: int
    activations: dict[int, np.ndarray] = field(default_factory=dict)  # layer -> (M, d)
    steered: dict[int, np.ndarray] = field(default_factory=dict)  # layer -> (M,) bool


@dataclass
class Episode:
    task: str
    seed: int
    frames: list[Frame]

    @property
    def success(self) -> bool:
        return any(f.success for f in self.frames)

    @property
    def actions(self) -> np.ndarray:
        return np.stack([f.action for f in self.frames]) if self.frames else np.zeros((0, 0), np.float32)

    def gate_rate(self, layer: int) -> float:
        """Fraction of (frame, step) pairs where the gate fired for the frame's token."""
        v = [f.steered[layer] for f in self.frames if layer in f.steered]
        return float(np.mean(np.concatenate(v))) if v else float("nan")


def as_vector_env(env) -> gym.vector.VectorEnv:
    if isinstance(env, gym.vector.VectorEnv):
        if env.num_envs != 1:
            raise ValueError("rollouts with capture run one environment at a time (num_envs == 1)")
        return env
    return gym.vector.SyncVectorEnv([lambda: env])


def _identity(x):
    return x


def _unbatch(obs: Any, i: int = 0):
    if isinstance(obs, dict):
        return {k: _unbatch(v, i) for k, v in obs.items()}
    return np.asarray(obs)[i].copy()


def _task_of(env: gym.vector.VectorEnv) -> str:
    for name in ("task_description", "task"):
        try:
            return str(list(env.call(name))[0])
        except (AttributeError, NotImplementedError):
            continue
    return ""


def _max_steps(env: gym.vector.VectorEnv, default: int = 300) -> int:
    try:
        return int(env.call("_max_episode_steps")[0])
    except Exception:  # noqa: BLE001
        return default


def run_episode(
    policy,
    env,
    seed: int,
    hooks: ExpertHooks,
    preprocessor: Callable | None = None,
    postprocessor: Callable | None = None,
    env_preprocessor: Callable | None = None,
    env_postprocessor: Callable | None = None,
    task_suffix: str = "",
    max_steps: int | None = None,
    reset_options: dict | None = None,
) -> Episode:
    """One episode; ``hooks`` must be installed (``with ExpertHooks(...)``)."""
    from lerobot.envs.utils import preprocess_observation
    from lerobot.utils.constants import ACTION

    venv = as_vector_env(env)
    pre = preprocessor or _identity
    post = postprocessor or _identity
    env_pre = env_preprocessor or _identity
    env_post = env_postprocessor or _identity
    adapter = hooks.adapter
    layers = sorted(hooks.capture_layers)
    steer_layers = sorted(hooks.steering)

    policy.reset()
    torch.manual_seed(seed)
    obs, _info = venv.reset(seed=[seed], options=reset_options)
    task = _task_of(venv)
    limit = max_steps or _max_steps(venv)
    frames: list[Frame] = []
    k = -1
    for _ in range(limit):
        raw = _unbatch(obs)
        o = preprocess_observation(obs)
        o["task"] = [task + task_suffix]
        o = pre(env_pre(o))
        before = hooks.chunk_index
        with torch.inference_mode():
            action = policy.select_action(o)
        if hooks.chunk_index != before:
            k = 0
        else:
            k += 1
        token = adapter.action_token(policy, k)
        action = post(action)
        action = env_post({ACTION: action})[ACTION] if env_postprocessor is not None else action
        a = action.to("cpu").numpy() if isinstance(action, torch.Tensor) else np.asarray(action)
        if a.ndim != 2 or a.shape[0] != 1:
            raise ValueError(f"expected an action of shape (1, action_dim), got {a.shape}")
        acts = {i: hooks.last_chunk[i][:, 0, token, :].copy() for i in layers if i in hooks.last_chunk}
        steered = {}
        for i in steer_layers:
            log = hooks.last_steer_log.get(i)
            if log:
                steered[i] = np.array([token in step[0] for step in log], dtype=bool)
        obs, reward, terminated, truncated, info = venv.step(a)
        success = _success(info)
        done = bool(terminated[0] or truncated[0])
        frames.append(
            Frame(
                observation=raw,
                action=a[0].astype(np.float32),
                reward=float(reward[0]),
                success=success,
                done=done,
                chunk=hooks.chunk_index,
                token=int(token),
                activations=acts,
                steered=steered,
            )
        )
        if done:
            break
    return Episode(task=task + task_suffix, seed=int(seed), frames=frames)


def _success(info: dict) -> bool:
    if "final_info" in info and isinstance(info["final_info"], dict) and "is_success" in info["final_info"]:
        return bool(np.asarray(info["final_info"]["is_success"]).reshape(-1)[0])
    if "is_success" in info:
        return bool(np.asarray(info["is_success"]).reshape(-1)[0])
    return False
