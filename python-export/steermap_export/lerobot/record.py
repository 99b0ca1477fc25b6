"""Record rollouts, with action-expert activations, as a LeRobotDataset (v3).

Every frame carries LeRobot's usual keys (``observation.images.*``,
``observation.state``, ``action``, ``next.reward``, ``next.success``, ``next.done``,
``task``) plus, for each captured layer ``i`` (non-negative index):

``steermap.activations.layer_{i}``  float32 (M, d)
    the residual leaving expert layer ``i`` at the token that produced this frame's
    action, for every flow-matching step m = 0..M-1 (the paper's pairing);
``steermap.token`` / ``steermap.chunk``  int64 (1,)
    that token's position in its chunk, and the chunk's index in the episode run;
``steermap.steered.layer_{i}``  bool (M,)   (steered runs only)
    whether the gate fired for this frame's token at each step.

``meta/steermap.json`` describes the capture (policy type, hook paths, the layer
arguments as given, M, d, chunk size, default tokens/aggregation, steering).
Rollouts are ordinary LeRobot data: ``LeRobotDataset(repo_id, root=...)`` loads them
and :mod:`.dataset_io` turns them into the fitting input.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from .hooks import ExpertHooks
from .rollout import Episode, run_episode

#: the video decoder named to LeRobot explicitly: its default probes torchcodec, which prints
#: one loading traceback per FFmpeg version where FFmpeg's shared libraries are missing (our
#: datasets store images, so the decoder is only a formality)
VIDEO_BACKEND = "pyav"

ACTION_NAMES_7 = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]
META_FILE = "meta/steermap.json"


def activation_key(layer: int) -> str:
    return f"steermap.activations.layer_{layer}"


def steered_key(layer: int) -> str:
    return f"steermap.steered.layer_{layer}"


def _obs_features(raw: dict[str, Any]) -> dict[str, tuple[str, np.ndarray]]:
    """LeRobot key -> (path in the raw obs, example), following ``preprocess_observation``."""
    out: dict[str, tuple[str, np.ndarray]] = {}
    pixels = raw.get("pixels")
    if isinstance(pixels, dict):
        for k, v in pixels.items():
            out[f"observation.images.{k}"] = (f"pixels/{k}", v)
    elif pixels is not None:
        out["observation.image"] = ("pixels", pixels)
    if "agent_pos" in raw:
        out["observation.state"] = ("agent_pos", raw["agent_pos"])
    if "environment_state" in raw:
        out["observation.environment_state"] = ("environment_state", raw["environment_state"])
    return out


def _lookup(raw: dict, path: str):
    v: Any = raw
    for p in path.split("/"):
        v = v[p]
    return v


def build_features(episode: Episode, layers: list[int], steer_layers: list[int], use_videos: bool) -> dict:
    f0 = episode.frames[0]
    feats: dict[str, dict] = {}
    for key, (_path, v) in _obs_features(f0.observation).items():
        v = np.asarray(v)
        if v.ndim == 3:
            feats[key] = {
                "dtype": "video" if use_videos else "image",
                "shape": tuple(v.shape),
                "names": ["height", "width", "channels"],
            }
        else:
            feats[key] = {"dtype": "float32", "shape": tuple(v.shape), "names": None}
    a = f0.action
    feats["action"] = {
        "dtype": "float32",
        "shape": tuple(a.shape),
        "names": ACTION_NAMES_7 if a.shape == (7,) else None,
    }
    feats["next.reward"] = {"dtype": "float32", "shape": (1,), "names": None}
    feats["next.success"] = {"dtype": "bool", "shape": (1,), "names": None}
    feats["next.done"] = {"dtype": "bool", "shape": (1,), "names": None}
    feats["steermap.token"] = {"dtype": "int64", "shape": (1,), "names": None}
    feats["steermap.chunk"] = {"dtype": "int64", "shape": (1,), "names": None}
    for i in layers:
        feats[activation_key(i)] = {
            "dtype": "float32",
            "shape": tuple(f0.activations[i].shape),
            "names": ["flow_step", "hidden"],
        }
    for i in steer_layers:
        M = len(f0.steered.get(i, ())) or 1
        feats[steered_key(i)] = {"dtype": "bool", "shape": (M,), "names": None}
    return feats


def frame_dict(frame, episode: Episode, features: dict, layers: list[int], steer_layers: list[int]) -> dict:
    out: dict[str, Any] = {"task": episode.task}
    for key, (path, _v) in _obs_features(frame.observation).items():
        if key not in features:
            continue
        v = np.asarray(_lookup(frame.observation, path))
        out[key] = v if v.ndim == 3 else v.astype(np.float32)
    out["action"] = frame.action.astype(np.float32)
    out["next.reward"] = np.array([frame.reward], dtype=np.float32)
    out["next.success"] = np.array([frame.success], dtype=bool)
    out["next.done"] = np.array([frame.done], dtype=bool)
    out["steermap.token"] = np.array([frame.token], dtype=np.int64)
    out["steermap.chunk"] = np.array([frame.chunk], dtype=np.int64)
    for i in layers:
        out[activation_key(i)] = frame.activations[i].astype(np.float32)
    for i in steer_layers:
        shape = features[steered_key(i)]["shape"]
        out[steered_key(i)] = frame.steered.get(i, np.zeros(shape, dtype=bool)).astype(bool)
    return out


def record(
    policy,
    runs: Iterable[tuple[Any, int]],
    root: str | Path,
    layers: list[int],
    repo_id: str = "local/steermap_rollouts",
    preprocessor=None,
    postprocessor=None,
    env_preprocessor=None,
    env_postprocessor=None,
    steering=None,
    task_suffix: str = "",
    fps: int | None = None,
    use_videos: bool = False,
    policy_id: str = "local/policy",
    max_steps: int | None = None,
    progress: bool = True,
    n_runs: int | None = None,
    on_episode=None,
):
    """Roll ``policy`` out over ``runs`` ((env, seed) pairs) and write a LeRobotDataset at ``root``.

    ``layers`` are the layers to capture (negatives allowed). ``steering`` (a
    :class:`~steermap_export.lerobot.steering.SteeringPlan`) records a steered run.
    Returns ``(dataset, episodes)``; the dataset is finalised.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm.auto import tqdm

    root = Path(root)
    runs = list(runs)
    hooks = ExpertHooks(policy)
    adapter = hooks.adapter
    layer_idx = [adapter.resolve_layer(policy, layer) for layer in layers]
    episodes: list[Episode] = []
    ds = None
    with hooks:
        hooks.capture(*layer_idx)
        if steering is not None:
            steering.install(hooks)
        steer_layers = sorted(hooks.steering)
        for env, seed in tqdm(runs, total=n_runs or len(runs), desc="episodes", disable=not progress):
            ep = run_episode(
                policy,
                env,
                seed,
                hooks,
                preprocessor=preprocessor,
                postprocessor=postprocessor,
                env_preprocessor=env_preprocessor,
                env_postprocessor=env_postprocessor,
                task_suffix=task_suffix,
                max_steps=max_steps,
            )
            if not ep.frames:
                continue
            if ds is None:
                features = build_features(ep, layer_idx, steer_layers, use_videos)
                env_fps = fps or _env_fps(env) or 20
                ds = LeRobotDataset.create(
                    repo_id=repo_id,
                    fps=env_fps,
                    features=features,
                    root=root,
                    use_videos=use_videos,
                    video_backend=VIDEO_BACKEND,
                )
            for fr in ep.frames:
                ds.add_frame(frame_dict(fr, ep, ds.features, layer_idx, steer_layers))
            ds.save_episode()
            episodes.append(ep)
            if on_episode is not None:
                on_episode(ep)
    if ds is None:
        raise RuntimeError("no frames recorded")
    ds.finalize()
    meta = {
        "format": "steermap-lerobot-activations",
        "version": 1,
        "policy_id": policy_id,
        "policy_type": adapter.policy_type,
        "layers": {
            str(i): {"layer": given, "hook": adapter.hook_path(policy, i), "key": activation_key(i)}
            for i, given in zip(layer_idx, layers)
        },
        "num_steps": adapter.num_steps(policy),
        "hidden_size": adapter.hidden_size(policy),
        "chunk_size": adapter.chunk_size(policy),
        "n_action_steps": adapter.n_action_steps(policy),
        "tokens": adapter.default_tokens(policy),
        "aggregation": adapter.default_aggregation,
        "activation_dtype": hooks.activation_dtype(layer_idx[0]) if layer_idx else "f32",
        "stored_dtype": "f32",
        "pairing": "each frame: the token that produced its action, every flow-matching step",
        "task_suffix": task_suffix,
        "steering": None
        if steering is None
        else {"layer": steering.layer, "alpha": steering.alpha, "method": steering.manifest.get("method")},
    }
    (root / META_FILE).write_text(json.dumps(meta, indent=2, sort_keys=True))
    return ds, episodes


def _env_fps(env) -> int | None:
    try:
        md = env.unwrapped.metadata if hasattr(env, "unwrapped") else env.metadata
        return int(md.get("render_fps")) if md.get("render_fps") else None
    except Exception:  # noqa: BLE001
        return None
