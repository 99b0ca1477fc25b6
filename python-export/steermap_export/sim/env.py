"""A small, fast, offline MuJoCo tabletop task with a gymnasium interface.

The scene (:data:`steermap_export.sim.scene.SCENE_XML`) holds a mocap end effector with a binary
gripper, a 4 cm cube and a green target pad. Actions follow LIBERO's
end-effector convention, 7 values in [-1, 1]:

    (dx, dy, dz, droll, dpitch, dyaw, gripper)

``dx, dy, dz`` move the end effector by ``action * max_delta`` metres per
control step (rotations are accepted and ignored: the end effector does not
rotate), ``gripper > 0`` closes the gripper and ``gripper <= 0`` opens it
(LIBERO: -1 open, +1 close). A closing gripper within ``grasp_radius`` of the
cube grasps it; the grasped cube follows the end effector kinematically and is
released to physics when the gripper opens.

Observations (LeRobot's env conventions, so ``lerobot.envs.utils.preprocess_observation``
maps them to ``observation.images.image`` and ``observation.state``):

    {"pixels": {"image": uint8 (H, W, 3)}, "agent_pos": float32 (8,)}

``agent_pos`` is LIBERO-shaped: end-effector xyz, axis-angle (always zero),
two finger positions. ``info`` carries ``is_success`` (the success flag),
``task`` and the object positions.

Tasks (``TASKS``) share the scene: reach the cube, lift it, place it on the pad.
Initial states are seeded: ``reset(seed=s)`` draws the cube, pad and end-effector
positions from ``numpy.random.default_rng(s)``; ``init_state(task, i)`` gives the
seed of the i-th fixed initial state of a task (LIBERO-style: 50 per task), so
the paper's splits (train / held-out initial states, seen / held-out tasks)
can be formed from (task, init-state) pairs.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import mujoco  # noqa: E402
from gymnasium import spaces  # noqa: E402

ACTION_DIM = 7
STATE_DIM = 8
N_INIT_STATES = 50


@dataclasses.dataclass(frozen=True)
class Task:
    name: str
    instruction: str
    max_steps: int


TASKS: dict[str, Task] = {
    "reach": Task("reach", "reach the red cube", 60),
    "lift": Task("lift", "pick up the red cube", 100),
    "place": Task("place", "put the red cube on the green pad", 150),
}
TASK_NAMES = list(TASKS)


def init_state(task: str, index: int) -> int:
    """Seed of the ``index``-th fixed initial state of ``task`` (0 <= index < 50)."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; known: {TASK_NAMES}")
    if not 0 <= index < N_INIT_STATES:
        raise ValueError(f"init-state index {index} outside [0, {N_INIT_STATES})")
    return 1000 * (TASK_NAMES.index(task) + 1) + index


def _scene_xml() -> str:
    from .scene import SCENE_XML

    return SCENE_XML


class TabletopEnv(gym.Env):
    """Gymnasium env for one tabletop task (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    WORKSPACE_LOW = np.array([-0.25, -0.25, 0.015])
    WORKSPACE_HIGH = np.array([0.25, 0.25, 0.35])
    LIFT_HEIGHT = 0.10
    #: lift succeeds once the grasped cube has stayed above LIFT_HEIGHT this many steps, so the
    #: episode does not end the moment the cube crosses a fixed height (how high and how fast
    #: the arm lifts stays part of the behaviour)
    LIFT_HOLD_STEPS = 10
    CUBE_HALF = 0.02

    def __init__(
        self,
        task: str = "lift",
        image_size: int = 64,
        max_delta: float = 0.02,
        n_substeps: int = 10,
        grasp_radius: float = 0.03,
        max_episode_steps: int | None = None,
        render_mode: str = "rgb_array",
        obs_type: str = "pixels_agent_pos",
    ):
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; known: {TASK_NAMES}")
        if obs_type not in ("pixels_agent_pos", "agent_pos"):
            raise ValueError(f"obs_type must be 'pixels_agent_pos' or 'agent_pos', got {obs_type!r}")
        self.task = task
        self.task_description = TASKS[task].instruction
        self.image_size = int(image_size)
        self.max_delta = float(max_delta)
        self.n_substeps = int(n_substeps)
        self.grasp_radius = float(grasp_radius)
        self.obs_type = obs_type
        self.render_mode = render_mode
        self._max_episode_steps = int(max_episode_steps or TASKS[task].max_steps)

        xml = _scene_xml()
        if self.image_size != 64:
            xml = xml.replace(
                'offwidth="64" offheight="64"', f'offwidth="{self.image_size}" offheight="{self.image_size}"'
            )
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        self._renderer: mujoco.Renderer | None = None
        self._cam = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, "front")
        self._cube_qadr = self.model.jnt_qposadr[mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, "cube_joint")]
        self._cube_vadr = self.model.jnt_dofadr[mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, "cube_joint")]
        self._pad_geom = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "pad")
        self._finger_l = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "ee_finger_l")
        self._finger_r = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "ee_finger_r")

        self.action_space = spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)
        obs = {"agent_pos": spaces.Box(-np.inf, np.inf, shape=(STATE_DIM,), dtype=np.float32)}
        if obs_type == "pixels_agent_pos":
            obs["pixels"] = spaces.Dict(
                {"image": spaces.Box(0, 255, shape=(self.image_size, self.image_size, 3), dtype=np.uint8)}
            )
        self.observation_space = spaces.Dict(obs)

        self._grasped = False
        self._closed = False
        self._grasp_offset = np.zeros(3)
        self._steps = 0
        self._lift_hold = 0
        self._carry_peaked = False
        self.expert_phase = ""

    # ----------------------------------------------------------------- state
    @property
    def ee_pos(self) -> np.ndarray:
        return self.data.mocap_pos[0].copy()

    @property
    def cube_pos(self) -> np.ndarray:
        return self.data.qpos[self._cube_qadr : self._cube_qadr + 3].copy()

    @property
    def pad_pos(self) -> np.ndarray:
        return self.model.geom_pos[self._pad_geom].copy()

    def _set_fingers(self) -> None:
        half = 0.021 if self._closed else 0.03
        self.model.geom_pos[self._finger_l][0] = -half
        self.model.geom_pos[self._finger_r][0] = half

    def _agent_pos(self) -> np.ndarray:
        finger = 0.021 if self._closed else 0.03
        return np.concatenate([self.ee_pos, np.zeros(3), [finger, -finger]]).astype(np.float32)

    def _obs(self) -> dict[str, Any]:
        obs: dict[str, Any] = {"agent_pos": self._agent_pos()}
        if self.obs_type == "pixels_agent_pos":
            obs["pixels"] = {"image": self.render()}
        return obs

    def _success(self) -> bool:
        cube, ee = self.cube_pos, self.ee_pos
        if self.task == "reach":
            return bool(np.linalg.norm(cube - ee) < self.grasp_radius)
        if self.task == "lift":
            return self._lift_hold >= self.LIFT_HOLD_STEPS
        # place: cube resting on the pad, released
        return bool(
            not self._grasped and np.linalg.norm(cube[:2] - self.pad_pos[:2]) < 0.04 and cube[2] < self.CUBE_HALF + 0.01
        )

    def _info(self) -> dict[str, Any]:
        return {
            "is_success": self._success(),
            "task": self.task_description,
            "ee_pos": self.ee_pos,
            "cube_pos": self.cube_pos,
            "grasped": self._grasped,
        }

    # ------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        if "init_state_id" in options:
            seed = init_state(self.task, int(options["init_state_id"]))
        rng = np.random.default_rng(seed) if seed is not None else self.np_random
        mujoco.mj_resetData(self.model, self.data)
        # cube and pad at least 12 cm apart, both inside the camera view
        while True:
            cube_xy = rng.uniform([-0.15, -0.05], [0.15, 0.15])
            pad_xy = rng.uniform([-0.15, -0.05], [0.15, 0.15])
            if np.linalg.norm(cube_xy - pad_xy) > 0.12:
                break
        ee = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.1, 0.0), rng.uniform(0.18, 0.24)])
        self.model.geom_pos[self._pad_geom][:2] = pad_xy
        self.data.qpos[self._cube_qadr : self._cube_qadr + 3] = [cube_xy[0], cube_xy[1], self.CUBE_HALF]
        self.data.qpos[self._cube_qadr + 3 : self._cube_qadr + 7] = [1, 0, 0, 0]
        self.data.mocap_pos[0] = ee
        self._grasped = False
        self._closed = False
        self._set_fingers()
        self._steps = 0
        self._lift_hold = 0
        self._carry_peaked = False
        self.expert_phase = ""
        mujoco.mj_forward(self.model, self.data)
        return self._obs(), self._info()

    def step(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(-1), -1.0, 1.0)
        if a.shape[0] != ACTION_DIM:
            raise ValueError(f"action must have {ACTION_DIM} values, got {a.shape[0]}")
        target = np.clip(self.ee_pos + a[:3] * self.max_delta, self.WORKSPACE_LOW, self.WORKSPACE_HIGH)
        close = bool(a[6] > 0)
        if close and not self._closed and not self._grasped:
            if np.linalg.norm(self.cube_pos - self.ee_pos) < self.grasp_radius:
                self._grasped = True
                self._grasp_offset = self.cube_pos - self.ee_pos
        if not close:
            self._grasped = False
        self._closed = close
        self._set_fingers()
        self.data.mocap_pos[0] = target
        for _ in range(self.n_substeps):
            if self._grasped:
                pos = target + self._grasp_offset
                pos[2] = max(pos[2], self.CUBE_HALF)
                self.data.qpos[self._cube_qadr : self._cube_qadr + 3] = pos
                self.data.qpos[self._cube_qadr + 3 : self._cube_qadr + 7] = [1, 0, 0, 0]
                self.data.qvel[self._cube_vadr : self._cube_vadr + 6] = 0.0
            mujoco.mj_step(self.model, self.data)
        self._steps += 1
        held = self._grasped and self.cube_pos[2] > self.LIFT_HEIGHT
        self._lift_hold = self._lift_hold + 1 if held else 0
        info = self._info()
        terminated = bool(info["is_success"])
        truncated = self._steps >= self._max_episode_steps and not terminated
        return self._obs(), float(terminated), terminated, truncated, info

    def render(self) -> np.ndarray:
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.image_size, self.image_size)
        self._renderer.update_scene(self.data, camera=self._cam)
        return self._renderer.render().copy()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ----------------------------------------------------------- scripted
    def expert_action(self, speed: float = 1.0, height: float = 0.12, vertical: float | None = None) -> np.ndarray:
        """A scripted solution of the current task (for tests, demos, and toy datasets).

        ``speed`` in (0, 1] scales the horizontal motion, ``vertical`` in (0, 1] (default:
        ``speed``) the vertical motion, each axis clipped to its rate; ``height`` is the lift
        height (lift) or the carrying height (place). Horizontal and vertical motion run at
        the same time (the approach descends while it travels, the transport rises while it
        travels), so the per-action |dz| of every moving phase is set by ``vertical``, not by
        which phase the arm is in. The phase of the returned action is in
        :attr:`expert_phase` (``approach``, ``descend``, ``grasp``, ``lift``, ``transport``,
        ``lower``, ``release``; ``reach`` for the reach task). Returns a 7-vector in [-1, 1].
        """
        vertical = speed if vertical is None else vertical
        ee, cube = self.ee_pos, self.cube_pos
        a = np.zeros(ACTION_DIM)

        def toward(goal: np.ndarray) -> np.ndarray:
            d = (goal - ee) / self.max_delta
            out = np.clip(d, -speed, speed)
            out[2] = np.clip(d[2], -vertical, vertical)
            return out

        if self.task == "reach":
            self.expert_phase = "reach"
            a[:3] = toward(cube)
            a[6] = -1.0
            return a.astype(np.float32)
        if not self._grasped:
            a[6] = -1.0
            if np.linalg.norm(ee[:2] - cube[:2]) > 0.01:
                # travel and descend to the hover point 5 cm above the cube at once
                self.expert_phase = "approach"
                a[:3] = toward(cube + np.array([0.0, 0.0, 0.05]))
            elif np.linalg.norm(cube - ee) > 0.01:
                self.expert_phase = "descend"
                a[:3] = toward(cube)
            else:
                self.expert_phase = "grasp"
                a[6] = 1.0
            return a.astype(np.float32)
        # grasped
        a[6] = 1.0
        if self.task == "lift":
            self.expert_phase = "lift"
            a[:3] = toward(np.array([ee[0], ee[1], height]))
            return a.astype(np.float32)
        pad = self.pad_pos
        if np.linalg.norm(ee[:2] - pad[:2]) > 0.01:
            # travel to the pad while rising to the carrying height, then (still travelling)
            # sinking towards the pad: an arc whose peak is ``height``
            self.expert_phase = "transport"
            if ee[2] >= height - 1e-6:
                self._carry_peaked = True
            z = self.CUBE_HALF + 0.03 - self._grasp_offset[2] if self._carry_peaked else height
            a[:3] = toward(np.array([pad[0], pad[1], z]))
        elif cube[2] > self.CUBE_HALF + 0.003:
            self.expert_phase = "lower"
            a[:3] = toward(np.array([pad[0], pad[1], self.CUBE_HALF - self._grasp_offset[2]]))
        else:
            self.expert_phase = "release"
            a[6] = -1.0
        return a.astype(np.float32)
