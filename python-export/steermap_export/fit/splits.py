"""Episode filtering and the paper's generalisation splits (DiMaS §4.2): which rows train, which are held out."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..data import StepData
from ..errors import ExportError

__all__ = ["SETTINGS", "Split", "make_split"]

#: setting name -> paper description (DiMaS §4.2)
SETTINGS = {
    "all": "all (successful) rows train; no held-out rows",
    "episodes-one-task": "Setting 1: held-out initial states (episodes) of one task",
    "episodes-suite": "Setting 2: held-out initial states across the tasks of a suite",
    "tasks-suite": "Setting 3: held-out tasks of a suite",
    "cross-suite": "Setting 4: train on one suite, evaluate on a disjoint suite",
}
_ALIASES = {"1": "episodes-one-task", "2": "episodes-suite", "3": "tasks-suite", "4": "cross-suite", "0": "all"}


@dataclass
class Split:
    setting: str
    train: np.ndarray  # bool [N]
    test: np.ndarray  # bool [N], may be all False
    info: dict = field(default_factory=dict)

    @property
    def has_test(self) -> bool:
        return bool(self.test.any())


def _count(x, n, what) -> int:
    """int -> count, float in (0,1) -> fraction of n (at least 1, at most n-1)."""
    if isinstance(x, bool):
        raise ExportError("unknown_split", f"{what} must be a count or a fraction")
    if isinstance(x, float) and 0.0 < x < 1.0:
        k = int(round(x * n))
        return min(max(k, 1), n - 1)
    k = int(x)
    if k != x or k < 1:
        raise ExportError("unknown_split", f"{what} must be a positive count or a fraction in (0, 1), got {x!r}")
    if k >= n:
        raise ExportError("unknown_split", f"{what}={k} leaves no held-out data (only {n} available)")
    return k


def _suite_rows(data: StepData, keep, suite, info: dict):
    rows = keep.copy()
    if suite is not None:
        sid = data.suite_id(suite)
        rows &= data.suite_index == sid
        info["suite"] = sid
    return rows


def _episodes_per_task(data: StepData, rows, train_episodes):
    """Per task of ``rows``: its first ``train_episodes`` episodes (by index) train, the rest test."""
    ep, task_ix = data.episode_index, data.task_index
    train = np.zeros(data.num_rows, dtype=bool)
    test = np.zeros(data.num_rows, dtype=bool)
    for t in np.unique(task_ix[rows]):
        sel = rows & (task_ix == t)
        eps = np.unique(ep[sel])
        if len(eps) < 2:
            raise ExportError(
                "unknown_split", f"task {int(t)} has {len(eps)} episode(s); held-out episodes need at least 2"
            )
        k = _count(train_episodes, len(eps), "train_episodes")
        train |= sel & np.isin(ep, eps[:k])
        test |= sel & np.isin(ep, eps[k:])
    return train, test


def _episodes_of_one_task(data: StepData, keep, task, train_episodes, info: dict):
    if task is None:
        raise ExportError("unknown_split", "episodes-one-task needs task=<task_index>")
    rows = keep & (data.task_index == int(task))
    if not rows.any():
        raise ExportError("unknown_split", f"task {task} has no (successful) rows")
    masks = _episodes_per_task(data, rows, train_episodes)
    info["task"] = int(task)
    return masks


def _held_out_tasks(data: StepData, rows, train_tasks, info: dict):
    """Tasks of ``rows`` sorted by id: the first ``train_tasks`` (or the listed ones) train, the rest test."""
    task_ix = data.task_index
    tasks = np.unique(task_ix[rows])
    if len(tasks) < 2:
        raise ExportError("unknown_split", f"held-out tasks need at least 2 tasks, found {len(tasks)}")
    if isinstance(train_tasks, (list, tuple, np.ndarray)):
        tr = np.asarray([int(t) for t in train_tasks])
        unknown = sorted(set(tr.tolist()) - set(tasks.tolist()))
        if unknown or len(tr) == 0 or len(set(tr.tolist())) >= len(tasks):
            raise ExportError("unknown_split", f"train_tasks {tr.tolist()} must be a proper subset of {tasks.tolist()}")
    else:
        tr = tasks[: _count(train_tasks, len(tasks), "train_tasks")]
    info["train_tasks"] = [int(t) for t in tr]
    info["test_tasks"] = [int(t) for t in np.setdiff1d(tasks, tr)]
    return rows & np.isin(task_ix, tr), rows & ~np.isin(task_ix, tr)


def _cross_suite(data: StepData, keep, train_suite, test_suite, info: dict):
    if train_suite is None or test_suite is None:
        raise ExportError("unknown_split", "cross-suite needs train_suite and test_suite")
    a, b = data.suite_id(train_suite), data.suite_id(test_suite)
    if a == b:
        raise ExportError("unknown_split", "cross-suite needs two different suites")
    info["train_suite"], info["test_suite"] = a, b
    return keep & (data.suite_index == a), keep & (data.suite_index == b)


def make_split(
    data: StepData,
    setting: str = "all",
    *,
    task=None,
    suite=None,
    train_suite=None,
    test_suite=None,
    train_episodes=0.8,
    train_tasks=0.5,
    success_only: bool = True,
) -> Split:
    """Row masks for one of :data:`SETTINGS` (also accepted: ``"1"``..``"4"``).

    * ``episodes-one-task`` (``task`` required): per the task's episodes sorted by
      ``episode_index``, the first ``train_episodes`` (count or fraction) train.
    * ``episodes-suite`` (``suite`` optional = all rows): the same per task, pooled.
    * ``tasks-suite`` (``suite`` optional): tasks sorted by id; the first
      ``train_tasks`` (count, fraction or explicit list of task ids) train, the rest test.
    * ``cross-suite``: all rows of ``train_suite`` train, all of ``test_suite`` test.

    ``success_only`` keeps only rows of successful episodes (train and test), as the paper.
    """
    data.validate()
    setting = _ALIASES.get(str(setting), setting)
    if setting not in SETTINGS:
        raise ExportError("unknown_split", f"unknown split {setting!r}; known: {', '.join(SETTINGS)} (or 1-4)")
    n = data.num_rows
    keep = data.episode_successful() if success_only else np.ones(n, dtype=bool)
    ep = data.episode_index
    info = {"setting": setting, "success_only": bool(success_only)}
    if setting == "all":
        train, test = keep.copy(), np.zeros(n, dtype=bool)
    elif setting == "episodes-one-task":
        train, test = _episodes_of_one_task(data, keep, task, train_episodes, info)
    elif setting == "episodes-suite":
        train, test = _episodes_per_task(data, _suite_rows(data, keep, suite, info), train_episodes)
    elif setting == "tasks-suite":
        train, test = _held_out_tasks(data, _suite_rows(data, keep, suite, info), train_tasks, info)
    else:
        train, test = _cross_suite(data, keep, train_suite, test_suite, info)
    if not train.any():
        raise ExportError("too_few_samples", f"split {setting!r} leaves no training rows (after success filtering)")
    info["train_rows"] = int(train.sum())
    info["test_rows"] = int(test.sum())
    info["train_episodes"] = int(len(np.unique(ep[train])))
    info["test_episodes"] = int(len(np.unique(ep[test])))
    return Split(setting, train, test, info)
