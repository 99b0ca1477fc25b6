"""Scripted demonstrations of the tabletop tasks as a LeRobotDataset (for ``lerobot-train``).

The scripted expert's horizontal speed, vertical speed and lift/carrying height vary per
episode (uniform in the ``speed``, ``vertical`` and ``height`` ranges), so a policy trained on
these demos has the behavioural spread (fast/slow, steep/gentle vertical motion, high/low)
that steering acts on::

    python -m steermap_export.sim.demonstrations --root outputs/demos --tasks reach,lift,place --episodes 50
    lerobot-train --dataset.repo_id=local/steermap_demos --dataset.root=outputs/demos \\
        --policy.type=smolvla --policy.device=cpu --policy.push_to_hub=false ...
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from .env import ACTION_DIM, STATE_DIM, TabletopEnv, init_state

#: LeRobot's video decoder, named explicitly (its default probes torchcodec, which prints
#: loading tracebacks where FFmpeg's libraries are missing; these datasets store images)
VIDEO_BACKEND = "pyav"

ACTION_NAMES = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]


def features(image_size: int = 64, use_videos: bool = False) -> dict:
    return {
        "observation.images.image": {
            "dtype": "video" if use_videos else "image",
            "shape": (image_size, image_size, 3),
            "names": ["height", "width", "channels"],
        },
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": ACTION_NAMES},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
    }


def record_episode(ds, env, obs, *, speed: float, height: float, vertical: float | None = None) -> bool:
    """Runs the scripted expert from ``obs`` (just reset) to the episode's end, adding every frame
    to the LeRobotDataset ``ds`` and saving the episode; returns whether it succeeded. ``env`` may
    be a wrapper of :class:`TabletopEnv` (its observations are what gets recorded)."""
    base = env.unwrapped
    success = False
    for _ in range(env._max_episode_steps):
        a = base.expert_action(speed=speed, height=height, vertical=vertical)
        nxt, r, term, trunc, info = env.step(a)
        ds.add_frame(
            {
                "task": env.task_description,
                "observation.images.image": obs["pixels"]["image"],
                "observation.state": obs["agent_pos"],
                "action": a.astype(np.float32),
                "next.reward": np.array([r], dtype=np.float32),
                "next.success": np.array([info["is_success"]], dtype=bool),
                "next.done": np.array([term or trunc], dtype=bool),
            }
        )
        obs = nxt
        if term or trunc:
            success = bool(info["is_success"])
            break
    ds.save_episode()
    return success


def collect(
    root: str | Path,
    tasks: list[str],
    episodes: int,
    repo_id: str = "local/steermap_demos",
    speed: tuple[float, float] = (0.4, 1.0),
    height: tuple[float, float] = (0.14, 0.28),
    vertical: tuple[float, float] | None = (0.3, 1.0),
    first_init_state: int = 0,
    image_size: int = 64,
    use_videos: bool = False,
    seed: int = 0,
    progress: bool = True,
):
    """Write ``episodes`` scripted episodes per task; returns the finalised LeRobotDataset."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm.auto import tqdm

    rng = np.random.default_rng(seed)
    ds = LeRobotDataset.create(
        repo_id=repo_id,
        fps=TabletopEnv.metadata["render_fps"],
        features=features(image_size, use_videos),
        root=root,
        use_videos=use_videos,
        video_backend=VIDEO_BACKEND,
    )
    todo = [(t, i) for t in tasks for i in range(episodes)]
    for task, i in tqdm(todo, desc="demos", disable=not progress):
        env = TabletopEnv(task, image_size=image_size)
        try:
            obs, _ = env.reset(seed=init_state(task, (first_init_state + i) % 50))
            sp, h = float(rng.uniform(*speed)), float(rng.uniform(*height))
            v = float(rng.uniform(*vertical)) if vertical is not None else None
            record_episode(ds, env, obs, speed=sp, height=h, vertical=v)
        finally:
            env.close()
    ds.finalize()
    return ds


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--root", required=True)
    p.add_argument("--repo_id", default="local/steermap_demos")
    p.add_argument("--tasks", default="reach,lift,place")
    p.add_argument("--episodes", type=int, default=50, help="per task")
    p.add_argument("--first_init_state", type=int, default=0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--video", action="store_true")
    a = p.parse_args(argv)
    ds = collect(
        a.root,
        [t for t in a.tasks.split(",") if t],
        a.episodes,
        a.repo_id,
        first_init_state=a.first_init_state,
        use_videos=a.video,
        seed=a.seed,
    )
    print(f"wrote {ds.num_episodes} episodes, {ds.num_frames} frames to {a.root}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
