"""On-disk input format of the exporter and its in-memory form.

One input holds, for every flow-matching step m = 0..M-1, the hidden
representations that produced each frame's action, plus per-row labels:

=========================  ==========  =========================================
key                        shape       meaning
=========================  ==========  =========================================
``steps.{m}.hidden``       [N, d]      representations at step m (f16/f32/f64);
                                       row i is the same frame for every step
``action``                 [N, A]      the action that frame produced
                                       (dx, dy, dz, ..., gripper)
``episode_index``          [N] int     episode id, unique across the whole input
``task_index``             [N] int     task id (constant within an episode)
``success``                [N] bool    per-row success flag; an episode is
                                       successful iff any of its rows is true
                                       (LeRobot ``next.success``)
``suite_index``            [N] int     optional: suite id (for the cross-suite
                                       split); names in ``meta["suites"]``
``frame_index``            [N] int     optional, informative
``meta``                   JSON        optional: policy_id, policy_type, hook,
                                       layer, tokens, activation_dtype, suites,
                                       tasks, description
=========================  ==========  =========================================

Containers: a ``.npz`` file (``meta`` as a 0-d string array), a directory of
``{key}.npy`` files (+ ``meta.json``; arrays are memory-mapped), or a
``.safetensors`` file (``meta`` as JSON in ``__metadata__["steermap_input"]``).
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ExportError

__all__ = ["StepData", "load_input", "save_input"]

_STEP_RE = re.compile(r"^steps\.(0|[1-9][0-9]*)\.hidden$")
_LABELS = ("episode_index", "task_index", "success")
_OPTIONAL = ("suite_index", "frame_index")


@dataclass
class StepData:
    """Representations per flow-matching step plus per-row labels (see module docstring)."""

    hidden: list
    action: np.ndarray
    episode_index: np.ndarray
    task_index: np.ndarray
    success: np.ndarray
    suite_index: np.ndarray | None = None
    frame_index: np.ndarray | None = None
    meta: dict = field(default_factory=dict)
    _validated: bool = field(default=False, repr=False, compare=False)

    @property
    def num_steps(self) -> int:
        return len(self.hidden)

    @property
    def num_rows(self) -> int:
        return int(self.action.shape[0])

    @property
    def hidden_size(self) -> int:
        return int(self.hidden[0].shape[1])

    def activation_dtype(self) -> str:
        dt = np.dtype(self.hidden[0].dtype)
        return "f16" if dt == np.float16 else "f32"

    # ------------------------------------------------------------------ checks
    def validate(self, check_finite: bool = True) -> StepData:
        """Shapes, label consistency and finiteness; raises :class:`ExportError`."""
        if self._validated:
            return self
        if not isinstance(self.hidden, (list, tuple)) or len(self.hidden) == 0:
            raise ExportError("step_mismatch", "input has no steps.{m}.hidden arrays")
        action = np.asarray(self.action)
        if action.ndim != 2 or action.shape[0] == 0:
            raise ExportError("input_shape", f"action must be [N, A] with N >= 1, got {action.shape}")
        n = action.shape[0]
        d = None
        for m, h in enumerate(self.hidden):
            if not hasattr(h, "shape") or len(h.shape) != 2:
                raise ExportError(
                    "input_shape", f"steps.{m}.hidden must be 2-D [N, d], got {getattr(h, 'shape', None)}"
                )
            if h.shape[0] != n:
                raise ExportError(
                    "input_shape", f"steps.{m}.hidden has {h.shape[0]} rows but action has {n} (rows must pair up)"
                )
            if d is None:
                d = h.shape[1]
            if h.shape[1] != d or d == 0:
                raise ExportError("input_shape", f"steps.{m}.hidden has hidden size {h.shape[1]}, steps.0 has {d}")
            if np.dtype(h.dtype).kind != "f":
                raise ExportError("invalid_input", f"steps.{m}.hidden must be floating point, got {h.dtype}")
        if np.dtype(action.dtype).kind not in "fiu":
            raise ExportError("invalid_input", f"action must be numeric, got {action.dtype}")
        for name in _LABELS + _OPTIONAL:
            v = getattr(self, name)
            if v is None:
                if name in _LABELS:
                    raise ExportError("invalid_input", f"missing label array {name!r}")
                continue
            v = np.asarray(v)
            if v.shape != (n,):
                raise ExportError("input_shape", f"{name} must have shape ({n},), got {v.shape}")
            if name == "success":
                if v.dtype.kind not in "biu":
                    raise ExportError("invalid_input", f"success must be bool or int, got {v.dtype}")
            elif v.dtype.kind not in "iu":
                raise ExportError("invalid_input", f"{name} must be an integer array, got {v.dtype}")
        self.action = action
        self.episode_index = np.asarray(self.episode_index).astype(np.int64)
        self.task_index = np.asarray(self.task_index).astype(np.int64)
        self.success = np.asarray(self.success).astype(bool)
        if self.suite_index is not None:
            self.suite_index = np.asarray(self.suite_index).astype(np.int64)
        # an episode belongs to one task (and one suite)
        for name in ("task_index", "suite_index"):
            lab = getattr(self, name)
            if lab is None:
                continue
            order = np.lexsort((lab, self.episode_index))
            e, t = self.episode_index[order], lab[order]
            same_ep = e[1:] == e[:-1]
            if np.any(same_ep & (t[1:] != t[:-1])):
                bad = int(e[1:][same_ep & (t[1:] != t[:-1])][0])
                raise ExportError(
                    "invalid_input",
                    f"episode {bad} has rows with different {name} values; episode_index must be unique across the input",
                )
        if check_finite:
            if not np.all(np.isfinite(action)):
                raise ExportError("input_non_finite", "action contains NaN or Inf")
            for m, h in enumerate(self.hidden):
                # chunked to keep memory flat on memory-mapped inputs
                step = max(1, (1 << 22) // max(1, d))
                for s in range(0, n, step):
                    blk = np.asarray(h[s : s + step])
                    if not np.all(np.isfinite(blk)):
                        bad = ~np.all(np.isfinite(blk), axis=1)
                        raise ExportError(
                            "input_non_finite",
                            f"steps.{m}.hidden contains NaN or Inf (first bad row {s + int(np.argmax(bad))})",
                        )
        if not isinstance(self.meta, dict):
            raise ExportError("invalid_input", "meta must be a JSON object")
        self._validated = True
        return self

    def episode_successful(self) -> np.ndarray:
        """Per row: whether the row's episode succeeded (any success flag in the episode)."""
        ep = self.episode_index
        uniq, inv = np.unique(ep, return_inverse=True)
        succ = np.zeros(len(uniq), dtype=bool)
        np.logical_or.at(succ, inv, self.success)
        return succ[inv]

    def suite_id(self, suite) -> int:
        """Resolve a suite given by name (``meta["suites"]``) or integer id."""
        if self.suite_index is None:
            raise ExportError("unknown_split", "this input has no suite_index; a suite-based split needs one")
        names = self.meta.get("suites")
        if isinstance(suite, str) and not suite.lstrip("-").isdigit():
            if not names or suite not in names:
                raise ExportError("unknown_split", f"unknown suite {suite!r}; known: {names}")
            return int(names.index(suite))
        sid = int(suite)
        if sid not in set(np.unique(self.suite_index).tolist()):
            raise ExportError("unknown_split", f"suite {sid} does not occur in the input")
        return sid


# ---------------------------------------------------------------------- I/O
def _from_mapping(get, keys, meta) -> StepData:
    steps = {}
    for k in keys:
        mt = _STEP_RE.match(k)
        if mt:
            steps[int(mt.group(1))] = k
    if not steps:
        raise ExportError("step_mismatch", "input has no steps.{m}.hidden arrays")
    m_max = max(steps)
    missing = [m for m in range(m_max + 1) if m not in steps]
    if missing:
        raise ExportError("step_mismatch", f"steps must be 0..{m_max} without gaps; missing steps {missing}")
    for k in ("action",) + _LABELS:
        if k not in keys:
            raise ExportError("invalid_input", f"input lacks required array {k!r}")
    data = StepData(
        hidden=[get(steps[m]) for m in range(m_max + 1)],
        action=get("action"),
        episode_index=get("episode_index"),
        task_index=get("task_index"),
        success=get("success"),
        suite_index=get("suite_index") if "suite_index" in keys else None,
        frame_index=get("frame_index") if "frame_index" in keys else None,
        meta=meta or {},
    )
    return data


def _parse_meta(raw, where) -> dict:
    if raw is None:
        return {}
    try:
        meta = json.loads(raw)
    except (ValueError, TypeError) as e:
        raise ExportError("invalid_input", f"{where}: meta is not valid JSON: {e}") from None
    if not isinstance(meta, dict):
        raise ExportError("invalid_input", f"{where}: meta must be a JSON object")
    return meta


def load_input(path, validate: bool = True) -> StepData:
    """Load an exporter input (``.npz``, directory of ``.npy``, or ``.safetensors``)."""
    p = Path(path)
    if not p.exists():
        raise ExportError("input_io", f"input {str(p)!r} does not exist")
    try:
        if p.is_dir():
            files = {f.name[: -len(".npy")]: f for f in p.iterdir() if f.name.endswith(".npy")}
            meta = {}
            if (p / "meta.json").exists():
                meta = _parse_meta((p / "meta.json").read_text(encoding="utf-8"), str(p))
            data = _from_mapping(lambda k: np.load(files[k], mmap_mode="r", allow_pickle=False), set(files), meta)
        elif p.name.endswith(".safetensors"):
            from safetensors import safe_open
            from safetensors.numpy import load_file

            with safe_open(str(p), framework="np") as f:
                md = f.metadata() or {}
            arrays = load_file(str(p))
            meta = _parse_meta(md.get("steermap_input"), str(p))
            data = _from_mapping(arrays.__getitem__, set(arrays), meta)
        else:
            z = np.load(p, allow_pickle=False)
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise ExportError(
                    "invalid_input", f"{str(p)!r} is not an .npz archive, a directory or a .safetensors file"
                )
            keys = set(z.files)
            meta = _parse_meta(str(z["meta"][()]) if "meta" in keys else None, str(p))
            data = _from_mapping(lambda k: z[k], keys - {"meta"}, meta)
    except ExportError:
        raise
    except (OSError, ValueError) as e:
        raise ExportError("input_io", f"cannot read input {str(p)!r}: {e}") from None
    if validate:
        data.validate()
    return data


def save_input(path, data: StepData) -> Path:
    """Write ``data`` as ``.npz`` (path ending in .npz) or as a directory of ``.npy`` files."""
    p = Path(path)
    arrays = {f"steps.{m}.hidden": np.asarray(h) for m, h in enumerate(data.hidden)}
    arrays["action"] = np.asarray(data.action)
    arrays["episode_index"] = np.asarray(data.episode_index)
    arrays["task_index"] = np.asarray(data.task_index)
    arrays["success"] = np.asarray(data.success)
    if data.suite_index is not None:
        arrays["suite_index"] = np.asarray(data.suite_index)
    if data.frame_index is not None:
        arrays["frame_index"] = np.asarray(data.frame_index)
    meta = json.dumps(data.meta, sort_keys=True)
    if p.suffix == ".npz":
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(p.name + ".tmp.npz")
        np.savez(tmp, meta=np.array(meta), **arrays)
        os.replace(tmp, p)
    else:
        p.mkdir(parents=True, exist_ok=True)
        for k, v in arrays.items():
            np.save(p / f"{k}.npy", v, allow_pickle=False)
        (p / "meta.json").write_text(meta + "\n", encoding="utf-8")
    return p
