"""The paper demo's stages: record, fit, validate (Rust CLI, wasm), steer (native, checked against the reference).

Each stage is a function over paths and plain data; :mod:`.pipeline` runs them in order.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np

from steermap_export.fit import (
    DIRECTIONS,
    FitConfig,
    SolverConfig,
    SplitConfig,
    StorageConfig,
    TailConfig,
    fit_artifact,
    write_artifact,
)
from steermap_export.native import find_cli, find_node

from .conditions import (
    BASELINE_ALPHA,
    DIMAS_ALPHA,
    DIMAS_SOLVER,
    EXACT_SOLVER,
    FEATURES,
    MAX_TAIL_SAMPLES,
    ROWS,
    artifact_name,
)
from .envs import HELD_OUT, TASKS, DemoEnv, seed_of

LAYER = -2
#: the git checkout this example lives in (its Rust build, wasm build and Node scripts)
REPO = Path(__file__).resolve().parents[2]

__all__ = [
    "DIRECTIONS",
    "FEATURES",
    "LAYER",
    "REPO",
    "Agreement",
    "CheckedBackend",
    "artifact_name",
    "baseline_config",
    "dimas_config",
    "fit_rows",
    "task_rows",
    "held_out_runs",
    "log",
    "record_baseline",
    "steermap_cli",
    "steered_condition",
    "validate_native",
    "validate_wasm",
]


def log(msg: str) -> None:
    print(f"[paper-demo {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def steermap_cli() -> Path | None:
    """The Rust CLI: ``$STEERMAP_CLI``, this checkout's release build, then ``PATH``."""
    return find_cli(prefer=[REPO / "target" / "release" / "steermap"])


class Agreement:
    """Native vs reference over the calls of one steered run."""

    def __init__(self) -> None:
        self.calls = 0
        self.calls_with_steering = 0
        self.max_abs_diff = 0.0
        self.max_rel_diff = 0.0
        self.steered_set_mismatches = 0
        self.alphas: set[float] = set()
        # how far steering moves the residual, on the artifact's selected tokens of every call
        self.dh_sum = 0.0  # sum of ||h_out - h_in|| over (call, selected token)
        self.h_sum = 0.0  # sum of ||h_in|| over the same rows (for scale)
        self.rows = 0  # (call, selected token) pairs
        self.rows_steered = 0  # of which the gate fired

    def add(self, out: np.ndarray, steered, ref: np.ndarray, ref_steered, alpha: float) -> None:
        self.calls += 1
        self.calls_with_steering += bool(ref_steered)
        self.alphas.add(float(alpha))
        if ref.size:
            d = np.abs(out.astype(np.float64) - ref)
            self.max_abs_diff = max(self.max_abs_diff, float(d.max()))
            self.max_rel_diff = max(self.max_rel_diff, float((d / np.maximum(1.0, np.abs(ref))).max()))
        if sorted(int(p) for p in steered) != sorted(int(p) for p in ref_steered):
            self.steered_set_mismatches += 1

    def summary(self) -> dict:
        assert len(self.alphas) <= 1, self.alphas
        alpha = next(iter(self.alphas)) if self.alphas else 0.5
        # the runtimes may round the blend (1 - a) h + a y differently by an f32 ulp; allow a few
        return {
            "calls": self.calls,
            "calls_with_steering": self.calls_with_steering,
            "max_abs_diff": self.max_abs_diff,
            "max_rel_diff": self.max_rel_diff,
            "steered_set_mismatches": self.steered_set_mismatches,
            "alpha": alpha,
            "agree": self.steered_set_mismatches == 0 and self.max_rel_diff <= 1e-6,
        }

    @staticmethod
    def merge(summaries: list[dict]) -> dict:
        """One :meth:`summary` over the calls of several (e.g. per-episode) summaries."""
        a = Agreement()
        for s in summaries:
            a.calls += s["calls"]
            a.calls_with_steering += s["calls_with_steering"]
            a.max_abs_diff = max(a.max_abs_diff, s["max_abs_diff"])
            a.max_rel_diff = max(a.max_rel_diff, s["max_rel_diff"])
            a.steered_set_mismatches += s["steered_set_mismatches"]
            if s["calls"]:
                a.alphas.add(float(s["alpha"]))
        return a.summary()


class CheckedBackend:
    """The in-policy backend (native) with a per-call reference check: every call is also run
    through the Python reference on a copy of its input, and the two are compared as they go."""

    def __init__(self, inner, oracle):
        self.inner = inner
        self.oracle = oracle
        self.manifest = inner.manifest
        self.agreement = Agreement()

    def apply(self, step, block, n_tokens, alpha):
        x = np.array(block, dtype=np.float32, copy=True)
        out, steered = self.inner.apply(step, block, n_tokens, alpha)
        ref, ref_steered = self.oracle.apply(step, x, n_tokens, alpha)
        out = np.asarray(out, dtype=np.float32).reshape(x.shape)
        self.agreement.add(out, steered, np.asarray(ref, dtype=np.float32).reshape(x.shape), ref_steered, alpha)
        toks = [t for t in self.manifest["target"]["tokens"] if t < x.shape[0]]
        a = self.agreement
        a.dh_sum += float(np.linalg.norm(out[toks].astype(np.float64) - x[toks], axis=1).sum())
        a.h_sum += float(np.linalg.norm(x[toks].astype(np.float64), axis=1).sum())
        a.rows += len(toks)
        a.rows_steered += len(steered)
        return out, steered


def record_baseline(policy, pre, post, root: Path, n_per_task: int):
    from steermap_export.lerobot.record import record

    runs = [(DemoEnv(t), seed_of(t, i)) for t in TASKS for i in range(n_per_task)]
    if root.exists():
        shutil.rmtree(root)
    _, eps = record(
        policy,
        runs,
        root,
        layers=[LAYER],
        preprocessor=pre,
        postprocessor=post,
        policy_id="steermap/paper-demo-tiny-smolvla",
        progress=True,
    )
    for env, _ in runs:
        env.close()
    return eps


def dimas_config(
    feature: str, direction: str, solver: str, seed: int, success_only: bool, max_tail: int = MAX_TAIL_SAMPLES
) -> FitConfig:
    """The paper's DiMaS fit (tau 0.25, linear SVC gate C = 0.1) with ``solver`` on at most
    :data:`.conditions.MAX_TAIL_SAMPLES` samples per tail; the plan is stored (``validate --deep``)."""
    return FitConfig(
        feature=feature,
        direction=direction,
        method="dimas",
        seed=seed,
        alpha=DIMAS_ALPHA,
        solver=SolverConfig(solver),
        storage=StorageConfig(plan=True),
        tails=TailConfig(max_samples=max_tail),
        split=SplitConfig(success_only=success_only),
    )


def baseline_config(feature: str, method: str, direction: str, seed: int, success_only: bool) -> FitConfig:
    return FitConfig(
        feature=feature,
        direction=direction,
        method=method,
        seed=seed,
        alpha=BASELINE_ALPHA,
        split=SplitConfig(success_only=success_only),
    )


def task_rows(data, task: str):
    """``data`` restricted to the rows of one task (Setting 3: fit on one task only)."""
    import dataclasses

    names = data.meta.get("tasks") or {}
    ids = [int(k) for k, v in (names.items() if isinstance(names, dict) else enumerate(names)) if v == task]
    if not ids:
        raise SystemExit(f"task {task!r} is not in the rollouts ({names})")
    keep = np.flatnonzero(np.isin(data.task_index, ids))

    def sub(x):
        return None if x is None else np.asarray(x)[keep]

    return dataclasses.replace(
        data,
        hidden=[h[keep] for h in data.hidden],
        action=data.action[keep],
        episode_index=data.episode_index[keep],
        task_index=data.task_index[keep],
        success=data.success[keep],
        suite_index=sub(data.suite_index),
        frame_index=sub(data.frame_index),
        _validated=False,
    )


def fit_rows(
    data,
    art_dir: Path,
    seed: int = 0,
    success_only: bool = True,
    rows=None,
    setting: int = 2,
    max_tail: int = MAX_TAIL_SAMPLES,
    dimas_solver: str = DIMAS_SOLVER,
    done=(),
    on_done=None,
) -> dict:
    """Every row of :data:`.conditions.ROWS` (or ``rows``), both features and directions:
    {(feature, row, direction): path}. Controls are built from the fitted artifacts.

    A resumable run passes the (feature, direction) groups whose files an earlier session wrote
    in full as ``done`` (they are not refitted: fitting is deterministic) and records each newly
    written group with ``on_done((feature, direction))``."""
    from steermap_export.fit.baselines import random_direction_control, shuffle_feature_labels, target_mean_control

    art_dir.mkdir(parents=True, exist_ok=True)
    names = [r.name for r in ROWS] if rows is None else list(rows)
    shuffled = shuffle_feature_labels(data, seed) if "dimas-shuffled" in names else None
    out = {}
    for feature in FEATURES:
        for direction in DIRECTIONS:
            if (feature, direction) in done and all(
                (art_dir / artifact_name(feature, row, direction, setting)).exists() for row in names
            ):
                for row in names:
                    out[(feature, row, direction)] = art_dir / artifact_name(feature, row, direction, setting)
                log(f"reused the {feature} {direction} artifacts of an earlier session")
                continue
            fitted = {}
            for row in names:
                t = time.time()
                if row == "dimas" or (row == "target-mean" and "dimas" not in fitted):
                    fitted["dimas"] = art = fit_artifact(
                        data, dimas_config(feature, direction, dimas_solver, seed, success_only, max_tail)
                    )
                if row == "dimas":
                    pass
                elif row == "dimas-exact":
                    art = fit_artifact(
                        data, dimas_config(feature, direction, EXACT_SOLVER, seed, success_only, max_tail)
                    )
                elif row == "target-mean":
                    art = target_mean_control(fitted["dimas"])
                elif row == "dimas-shuffled":
                    art = fit_artifact(
                        shuffled, dimas_config(feature, direction, dimas_solver, seed, success_only, max_tail)
                    )
                elif row in ("mean-difference", "random-direction"):
                    if "mean-difference" not in fitted:
                        fitted["mean-difference"] = fit_artifact(
                            data, baseline_config(feature, "mean-difference", direction, seed, success_only)
                        )
                    art = fitted["mean-difference"]
                    if row == "random-direction":
                        art = random_direction_control(art, seed)
                elif row == "regression":
                    art = fit_artifact(data, baseline_config(feature, "regression", direction, seed, success_only))
                else:
                    raise ValueError(f"unknown row {row!r}")
                path = art_dir / artifact_name(feature, row, direction, setting)
                write_artifact(path, art)
                out[(feature, row, direction)] = path
                log(f"fitted {path.name} in {time.time() - t:.1f} s")
            if on_done is not None:
                on_done((feature, direction))
    return out


def validate_native(cli: Path, paths: list[Path]) -> dict:
    res = {}
    for p in paths:
        r = subprocess.run([str(cli), "validate", "--deep", str(p)], capture_output=True, text=True)
        res[p.name] = {"ok": r.returncode == 0, "output": (r.stdout + r.stderr).strip()[-300:]}
    return res


def validate_wasm(paths: list[Path]) -> dict:
    """Load, deep-validate and prepare each artifact with the wasm build in Node (the checkout's
    ``tests/wasm/validate-files.mjs``, which loads ``wasm/pkg/node``)."""
    script = REPO / "tests" / "wasm" / "validate-files.mjs"
    node = find_node()
    if node is None or not (REPO / "wasm" / "pkg" / "node" / "steermap_wasm.js").exists():
        return {p.name: {"ok": False, "output": "node or wasm/pkg/node missing (scripts/build-wasm.sh)"} for p in paths}
    r = subprocess.run([str(node), str(script), *map(str, paths)], capture_output=True, text=True, cwd=REPO)
    res = {}
    for line in r.stdout.splitlines():
        try:
            d = json.loads(line)
        except json.JSONDecodeError:
            continue
        res[Path(d["file"]).name] = {"ok": bool(d.get("ok")), "output": line}
    for p in paths:
        res.setdefault(p.name, {"ok": False, "output": (r.stderr or "no output")[-300:]})
    return res


def held_out_runs(n_per_task: int, tasks=TASKS):
    """[(env, seed, task, init index)] over the first ``n_per_task`` held-out init states."""
    return [(DemoEnv(t), seed_of(t, HELD_OUT[i]), t, HELD_OUT[i]) for t in tasks for i in range(n_per_task)]


def steered_condition(policy, pre, post, runs, path: Path, alpha: float, desc: str, on_episode=None):
    """Rollouts steered by the native runtime (the ``steermap`` wheel), each call checked against
    the reference: (episodes, per-episode perturbation dicts, per-episode agreement summaries,
    layer); :meth:`Agreement.merge` of the summaries is the condition's agreement.

    Episodes run one at a time so that each gets its own perturbation size (mean ||dh|| over
    its (call, selected token) rows, gate firing or not) and agreement; ``on_episode(index,
    episode, perturbation, agreement, layer)`` is called after each (a resumable run records it)."""
    from tqdm.auto import tqdm

    from steermap_export.lerobot.evaluate import run_condition
    from steermap_export.lerobot.steering import BACKENDS, load_steering

    if "native" not in BACKENDS:
        raise SystemExit("the steermap wheel is not installed: scripts/build-python-wheel.sh (or scripts/setup.sh)")
    plan = load_steering(policy, path, alpha=alpha, backend="native")
    plan.backend = CheckedBackend(plan.backend, BACKENDS["reference"](str(path)))
    eps, pert, agree = [], [], []
    for i, run in enumerate(tqdm(runs, desc=desc)):
        ag = plan.backend.agreement = Agreement()
        eps += run_condition(policy, [run[:2]], steering=plan, preprocessor=pre, postprocessor=post, progress=False)
        n = ag.rows
        pert.append(
            {
                "mean_dh": ag.dh_sum / n if n else float("nan"),
                "mean_h": ag.h_sum / n if n else float("nan"),
                "steered_fraction": ag.rows_steered / n if n else float("nan"),
            }
        )
        agree.append(ag.summary())
        if on_episode is not None:
            on_episode(i, eps[-1], pert[-1], agree[-1], plan.layer)
    return eps, pert, agree, plan.layer
