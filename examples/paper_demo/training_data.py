"""Scripted demonstrations for the demo policy (speeds and heights vary per episode).

The sim's scripted expert (``TabletopEnv.expert_action``) with a per-episode horizontal speed
in ``speed``, vertical speed in ``vertical`` and lift/carrying height in ``height``; horizontal
and vertical motion run at once, so the per-action |dz| of every moving phase reflects the
episode's vertical speed (see :mod:`.tail_check`); observations as in :mod:`.envs`
(``privileged=False``: the image-only observation, the same scripted actions).
"""

from __future__ import annotations

import numpy as np

from steermap_export.sim.demonstrations import VIDEO_BACKEND, features, record_episode

from .envs import DEMO_STATE_DIM, N_TRAIN_INIT, STATE_DIM, TASKS, DemoEnv, seed_of

#: per-episode ranges of the scripted expert's parameters (uniform)
SPEED = (0.3, 1.0)  # horizontal speed
VERTICAL_SPEED = (0.3, 1.0)
HEIGHT = (0.14, 0.28)  # lift height (lift) / carrying height (place), metres


def collect(
    root,
    tasks=TASKS,
    episodes: int = N_TRAIN_INIT,
    speed=SPEED,
    height=HEIGHT,
    vertical=VERTICAL_SPEED,
    seed: int = 0,
    repeats: int = 1,
    repo_id: str = "local/paper_demo_demos",
    progress: bool = True,
    privileged: bool = True,
):
    """``repeats`` x ``episodes`` demos per task on init states 0..episodes-1 (training split);
    ``privileged=False`` records the image-only observation (:class:`.envs.DemoEnv`)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm.auto import tqdm

    feats = features(64, False)
    feats["observation.state"] = {
        "dtype": "float32",
        "shape": (DEMO_STATE_DIM if privileged else STATE_DIM,),
        "names": None,
    }
    rng = np.random.default_rng(seed)
    ds = LeRobotDataset.create(
        repo_id=repo_id, fps=20, features=feats, root=root, use_videos=False, video_backend=VIDEO_BACKEND
    )
    todo = [(t, i) for _ in range(repeats) for t in tasks for i in range(episodes)]
    n_ok = 0
    for task, i in tqdm(todo, desc="demos", disable=not progress):
        env = DemoEnv(task, privileged=privileged)
        try:
            obs, _ = env.reset(seed=seed_of(task, i % 50))
            sp, h, v = float(rng.uniform(*speed)), float(rng.uniform(*height)), float(rng.uniform(*vertical))
            n_ok += int(record_episode(ds, env, obs, speed=sp, height=h, vertical=v))
        finally:
            env.close()
    ds.finalize()
    return ds, n_ok / max(1, len(todo))
