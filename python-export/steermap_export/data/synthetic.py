"""Synthetic fitting inputs with known structure (tests, benchmark, examples).

Every frame has a latent speed u drawn from a two-component mixture ("slow"
around 0.3, "fast" around 0.8). Its action moves the end effector by
``speed_scale * u`` along a random unit direction, so ``speed = speed_scale*u``
exactly, and |dz| correlates with u. The representation at flow-matching step m is

    h = base_m + u * sep * v_m + task_offset[task] + noise * N(0, I)

i.e. two Gaussian clusters in R^d whose position along v_m tracks speed; the
direction v_m rotates slowly with m. Episodes are grouped into tasks, tasks
into suites; a fraction of episodes fails.
"""

from __future__ import annotations

import numpy as np

from .dataset import StepData

__all__ = ["make_synthetic", "DEFAULT_META"]

DEFAULT_META = {
    "policy_id": "synthetic/two-clusters",
    "policy_type": "synthetic",
    "hook": "model.expert.layers.0",
    "layer": 0,
    "tokens": [0],
    "activation_dtype": "f32",
}


def make_synthetic(
    *,
    d: int = 16,
    num_steps: int = 3,
    n_suites: int = 2,
    tasks_per_suite: int = 2,
    episodes_per_task: int = 6,
    frames: int = 20,
    action_dim: int = 7,
    sep: float = 6.0,
    noise: float = 1.0,
    task_spread: float = 0.5,
    speed_scale: float = 1.0,
    success_rate: float = 0.85,
    dtype=np.float32,
    seed: int = 0,
) -> StepData:
    rng = np.random.default_rng(seed)
    n_tasks = n_suites * tasks_per_suite
    n_ep = n_tasks * episodes_per_task
    n = n_ep * frames
    base = rng.normal(size=(num_steps, d))
    v0 = rng.normal(size=d)
    v1 = rng.normal(size=d)
    dirs = []
    for m in range(num_steps):
        th = 0.3 * m
        v = np.cos(th) * v0 + np.sin(th) * v1
        dirs.append(v / np.linalg.norm(v))
    task_off = task_spread * rng.normal(size=(n_tasks, d))

    ep = np.repeat(np.arange(n_ep), frames)
    task = ep // episodes_per_task
    suite = task // tasks_per_suite
    frame = np.tile(np.arange(frames), n_ep)
    fast = rng.random(n) < 0.5
    u = np.where(fast, rng.normal(0.8, 0.08, n), rng.normal(0.3, 0.08, n))
    u = np.clip(u, 0.02, 1.2)
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    action = np.zeros((n, action_dim))
    action[:, :3] = speed_scale * u[:, None] * direction
    if action_dim > 3:
        action[:, 3 : action_dim - 1] = 0.05 * rng.normal(size=(n, max(0, action_dim - 4)))
        action[:, -1] = np.where(rng.random(n) < 0.5, -1.0, 1.0)
    ep_success = rng.random(n_ep) < success_rate
    ep_success[: max(1, n_ep // 10)] = True  # never all failures
    success = np.zeros(n, dtype=bool)
    last = frame == frames - 1
    success[last] = ep_success[ep[last]]

    hidden = []
    for m in range(num_steps):
        h = base[m] + (u * sep)[:, None] * dirs[m] + task_off[task] + noise * rng.normal(size=(n, d))
        hidden.append(h.astype(dtype))
    meta = dict(DEFAULT_META)
    meta["suites"] = [f"suite-{s}" for s in range(n_suites)]
    meta["description"] = f"synthetic two-cluster data, seed={seed}, d={d}, M={num_steps}"
    return StepData(
        hidden=hidden,
        action=action.astype(np.float32),
        episode_index=ep.astype(np.int64),
        task_index=task.astype(np.int64),
        success=success,
        suite_index=suite.astype(np.int64),
        frame_index=frame.astype(np.int64),
        meta=meta,
    )
