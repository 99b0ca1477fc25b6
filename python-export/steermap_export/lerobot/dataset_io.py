"""A recorded LeRobotDataset -> the fitting input (:class:`steermap_export.data.StepData`).

Reads only the tabular columns (no image decoding): the activations of one layer,
``action``, ``episode_index``, ``task_index``, ``next.success``, ``frame_index``,
and ``meta/steermap.json`` for the policy/hook description. Several datasets (e.g.
one per suite) can be concatenated with :func:`concat_step_data`; episode indices are
renumbered to stay unique and ``suite_index`` is set.

Example::

    from steermap_export.lerobot.dataset_io import load_step_data
    from steermap_export.fit import fit_artifact, write_artifact
    data = load_step_data("outputs/rollouts", layer=-2)
    art = fit_artifact(data, feature="speed", direction="decrease", method="dimas")
    write_artifact("speed-down.steer.safetensors", art)
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .record import META_FILE, VIDEO_BACKEND, activation_key


def read_capture_meta(root: str | Path) -> dict:
    p = Path(root) / META_FILE
    if not p.exists():
        raise FileNotFoundError(f"{p} not found: {root} was not recorded by steermap-export record")
    return json.loads(p.read_text())


def _resolve(meta: dict, layer: int | None) -> tuple[int, dict]:
    layers = {int(k): v for k, v in meta["layers"].items()}
    if layer is None:
        if len(layers) != 1:
            raise ValueError(f"the dataset holds layers {sorted(layers)}; pass layer=")
        return next(iter(layers.items()))
    for i, info in layers.items():
        if layer in (i, info.get("layer")):
            return i, info
    # a negative index that was recorded as its non-negative form under another spelling
    raise ValueError(
        f"layer {layer} was not recorded; recorded: "
        + ", ".join(f"{i} (given as {v.get('layer')})" for i, v in sorted(layers.items()))
    )


def load_step_data(root: str | Path, layer: int | None = None, repo_id: str = "local/steermap_rollouts"):
    """Load a recorded dataset as :class:`~steermap_export.data.StepData` for one layer."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from ..data import StepData

    root = Path(root)
    meta = read_capture_meta(root)
    i, info = _resolve(meta, layer)
    key = info.get("key", activation_key(i))
    ds = LeRobotDataset(
        repo_id, root=root, video_backend=VIDEO_BACKEND
    )  # metadata (tasks, episodes); columns via pyarrow below
    tab = _read_columns(root, [key, "action", "episode_index", "task_index", "next.success", "frame_index", "index"])
    n = len(tab["index"])
    M, d = meta["num_steps"], meta["hidden_size"]
    tab[key] = tab[key].reshape(n, M, d)
    tab["action"] = tab["action"].reshape(n, -1)
    order = np.argsort(tab["index"], kind="stable")
    tab = {k: v[order] for k, v in tab.items()}
    acts = np.ascontiguousarray(tab[key], dtype=np.float32)
    action = np.ascontiguousarray(tab["action"], dtype=np.float32)
    success = np.asarray(tab["next.success"]).reshape(-1).astype(bool)
    tasks = _task_names(ds)
    step_meta = {
        "policy_id": meta["policy_id"],
        "policy_type": meta["policy_type"],
        "hook": info["hook"],
        "layer": info.get("layer", i),
        "tokens": meta["tokens"],
        "activation_dtype": meta.get("activation_dtype", "f32"),
        "tasks": tasks,
        "description": f"LeRobotDataset at {root} ({ds.num_episodes} episodes, {len(action)} frames)",
    }
    return StepData(
        hidden=[np.ascontiguousarray(acts[:, m, :]) for m in range(acts.shape[1])],
        action=action,
        episode_index=np.asarray(tab["episode_index"]).reshape(-1).astype(np.int64),
        task_index=np.asarray(tab["task_index"]).reshape(-1).astype(np.int64),
        success=success,
        frame_index=np.asarray(tab["frame_index"]).reshape(-1).astype(np.int64),
        meta=step_meta,
    )


def _read_columns(root: Path, cols: list[str]) -> dict[str, np.ndarray]:
    """Columns of every data parquet file, nested lists flattened (row-major)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    files = sorted((root / "data").rglob("*.parquet"))
    if not files:
        raise FileNotFoundError(f"no parquet files under {root / 'data'}")
    out: dict[str, list[np.ndarray]] = {c: [] for c in cols}
    for f in files:
        t = pq.read_table(f, columns=cols)
        for c in cols:
            arr = t.column(c).combine_chunks()
            while (
                pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type) or pa.types.is_fixed_size_list(arr.type)
            ):
                arr = arr.flatten()
            out[c].append(arr.to_numpy(zero_copy_only=False))
    n = sum(len(x) for x in out["index"]) if "index" in out else None
    res = {c: np.concatenate(v) for c, v in out.items()}
    if n is not None:
        for c in ("episode_index", "task_index", "next.success", "frame_index"):
            if c in res and len(res[c]) != n:
                raise ValueError(f"column {c} has {len(res[c])} values for {n} rows")
    return res


def _task_names(ds) -> list[str]:
    tasks = ds.meta.tasks  # DataFrame indexed by task string with a task_index column
    try:
        order = sorted(((int(r.task_index), str(t)) for t, r in tasks.iterrows()))
        return [t for _, t in order]
    except Exception:  # noqa: BLE001
        return []


def concat_step_data(parts, suites: list[str] | None = None):
    """Concatenate StepData from several datasets (episode ids renumbered, suite_index set)."""
    from ..data import StepData

    parts = list(parts)
    M = parts[0].num_steps
    if any(p.num_steps != M for p in parts):
        raise ValueError("datasets have different numbers of flow-matching steps")
    offset = 0
    eps, tasks, sidx, task_names = [], [], [], []
    task_ids: dict[str, int] = {}
    for s, p in enumerate(parts):
        eps.append(p.episode_index + offset)
        offset += int(p.episode_index.max()) + 1
        names = p.meta.get("tasks") or [str(t) for t in range(int(p.task_index.max()) + 1)]
        remap = np.array([task_ids.setdefault(n, len(task_ids)) for n in names], dtype=np.int64)
        tasks.append(remap[p.task_index])
        sidx.append(np.full(p.num_rows, s, dtype=np.int64))
    task_names = [n for n, _ in sorted(task_ids.items(), key=lambda kv: kv[1])]
    meta = dict(parts[0].meta)
    meta["tasks"] = task_names
    meta["suites"] = suites or [f"suite_{s}" for s in range(len(parts))]
    return StepData(
        hidden=[np.concatenate([p.hidden[m] for p in parts]) for m in range(M)],
        action=np.concatenate([p.action for p in parts]),
        episode_index=np.concatenate(eps),
        task_index=np.concatenate(tasks),
        success=np.concatenate([p.success for p in parts]),
        suite_index=np.concatenate(sidx),
        frame_index=np.concatenate([p.frame_index for p in parts]),
        meta=meta,
    )
