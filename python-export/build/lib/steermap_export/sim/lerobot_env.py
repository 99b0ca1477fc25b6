"""LeRobot env plugin: ``--env.type=steermap_sim``.

Registers :class:`SteermapSimEnv` with LeRobot's ``EnvConfig`` choice registry
(no LeRobot file is modified). LeRobot's own tools find it with
``--env.discover_packages_path=steermap_export.sim``, e.g.::

    lerobot-eval --policy.path=... --env.type=steermap_sim --env.task=lift,place \\
        --env.discover_packages_path=steermap_export.sim --eval.n_episodes=10 --eval.batch_size=1

``task`` is one task name or a comma-separated list (``reach``, ``lift``,
``place``); ``create_envs`` returns ``{"steermap_sim": {task_id: VectorEnv}}``,
task ids in the order given, as LeRobot's multi-task benchmarks do.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gymnasium as gym
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from .env import ACTION_DIM, STATE_DIM, TASK_NAMES, TabletopEnv

IMAGE_KEY = f"{OBS_IMAGES}.image"


def parse_tasks(task: str | None) -> list[str]:
    names = [t.strip() for t in (task or "").split(",") if t.strip()]
    if not names:
        raise ValueError(f"no task given; known: {TASK_NAMES}")
    for t in names:
        if t not in TASK_NAMES:
            raise ValueError(f"unknown steermap_sim task {t!r}; known: {TASK_NAMES}")
    return names


@EnvConfig.register_subclass("steermap_sim")
@dataclass
class SteermapSimEnv(EnvConfig):
    task: str | None = "lift"
    fps: int = 20
    episode_length: int | None = None
    image_size: int = 64
    obs_type: str = "pixels_agent_pos"
    render_mode: str = "rgb_array"
    features: dict[str, PolicyFeature] = field(
        default_factory=lambda: {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
        }
    )
    features_map: dict[str, str] = field(
        default_factory=lambda: {ACTION: ACTION, "agent_pos": OBS_STATE, "pixels/image": IMAGE_KEY}
    )

    def __post_init__(self):
        parse_tasks(self.task)
        if self.obs_type == "pixels_agent_pos":
            self.features["pixels/image"] = PolicyFeature(
                type=FeatureType.VISUAL, shape=(self.image_size, self.image_size, 3)
            )

    @property
    def package_name(self) -> str:
        return "steermap_export.sim"

    @property
    def gym_kwargs(self) -> dict:
        kw = {"image_size": self.image_size, "obs_type": self.obs_type, "render_mode": self.render_mode}
        if self.episode_length is not None:
            kw["max_episode_steps"] = self.episode_length
        return kw

    def make_one(self, task: str) -> gym.Env:
        env = TabletopEnv(task=task, **self.gym_kwargs)
        return gym.wrappers.TimeLimit(env, max_episode_steps=env._max_episode_steps)

    def create_envs(self, n_envs: int, use_async_envs: bool = False):
        env_cls = gym.vector.AsyncVectorEnv if (use_async_envs and n_envs > 1) else gym.vector.SyncVectorEnv
        out: dict[int, gym.vector.VectorEnv] = {}
        for task_id, task in enumerate(parse_tasks(self.task)):
            fns = [lambda task=task: self.make_one(task) for _ in range(n_envs)]
            try:
                from gymnasium.vector import AutoresetMode

                out[task_id] = env_cls(fns, autoreset_mode=AutoresetMode.SAME_STEP)
            except ImportError:  # gymnasium < 1.1
                out[task_id] = env_cls(fns)
        return {"steermap_sim": out}
