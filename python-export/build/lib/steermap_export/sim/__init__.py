"""An offline simulated tabletop task for steermap rollouts (MuJoCo + gymnasium).

Importing this package registers the gymnasium ids ``steermap_sim/Reach-v0``,
``steermap_sim/Lift-v0`` and ``steermap_sim/Place-v0``, and, when LeRobot is
installed, the LeRobot env type ``steermap_sim`` (see :mod:`.lerobot_env`), so
LeRobot's tooling can use it with
``--env.type=steermap_sim --env.discover_packages_path=steermap_export.sim``.
"""

from __future__ import annotations

import os

# MuJoCo picks its OpenGL backend when it is first imported: headless EGL unless the user chose.
os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402

from .env import ACTION_DIM, N_INIT_STATES, STATE_DIM, TASK_NAMES, TASKS, TabletopEnv, init_state  # noqa: E402

GYM_IDS = {name: f"steermap_sim/{name.capitalize()}-v0" for name in TASK_NAMES}

for _name, _id in GYM_IDS.items():
    if _id not in gym.registry:
        gym.register(
            id=_id,
            entry_point="steermap_export.sim.env:TabletopEnv",
            kwargs={"task": _name},
            max_episode_steps=TASKS[_name].max_steps,
        )

try:  # the LeRobot env plugin is optional
    from . import lerobot_env  # noqa: F401
except ImportError:  # lerobot not installed
    lerobot_env = None  # type: ignore[assignment]

__all__ = [
    "ACTION_DIM",
    "GYM_IDS",
    "N_INIT_STATES",
    "STATE_DIM",
    "TASKS",
    "TASK_NAMES",
    "TabletopEnv",
    "init_state",
]
