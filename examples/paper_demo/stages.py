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
    TargetBinding,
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
    VLM_ROWS,
    artifact_name,
    vlm_artifact_name,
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
    "load_vlm_capture",
    "record_vlm",
    "steered_vlm_condition",
    "task_rows",
    "vlm_step_data",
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
        # the committed full run was fitted with POT's float64 arithmetic; keep it reproducible
        solver=SolverConfig(solver, {"products": "float64"} if solver == "lowrank" else None),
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


def record_vlm(policy, pre, post, path: Path, n_per_task: int) -> dict:
    """The VLM side of the fitting rollouts: the same runs as :func:`record_baseline` (same init
    states, env seeds and flow noise, so the same frames and actions), with the token mean of
    every VLM layer's output in each chunk's prefix pass captured per frame
    (:func:`steermap_export.lerobot.vlm.record_vlm_means`). Saved to ``path`` (``.npz``, written
    atomically); not a steermap artifact, only the fitting input of the VLM rows."""
    from steermap_export.lerobot.vlm import record_vlm_means

    runs = [(DemoEnv(t), seed_of(t, i)) for t in TASKS for i in range(n_per_task)]
    try:
        cap = record_vlm_means(policy, runs, preprocessor=pre, postprocessor=post)
    finally:
        for env, _ in runs:
            env.close()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **cap)
    tmp.replace(path)
    return cap


def load_vlm_capture(path: Path) -> dict:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def vlm_step_data(data, vlm: dict, layer: int):
    """The fitting input of VLM layer ``layer``: ``data`` (the recorded fitting rollouts: their
    actions, episodes and success, hence the same tails as the FM rows) with its hidden states
    replaced by that layer's per-frame token mean from :func:`record_vlm` (one "step": the prefix
    pass). Refuses a capture whose frames are not the rollouts' frames."""
    import dataclasses

    means = vlm["means"]
    n = data.num_rows
    if len(means) != n or not np.array_equal(np.asarray(data.episode_index), vlm["episode"]):
        raise SystemExit(
            f"the VLM capture ({len(means)} frames) does not pair with the fitting rollouts ({n} frames); "
            "delete it and its progress.json entry (vlm_fit) to record it again"
        )
    if data.frame_index is not None and not np.array_equal(np.asarray(data.frame_index), vlm["frame"]):
        raise SystemExit("the VLM capture's frame order differs from the fitting rollouts'")
    diff = float(np.abs(np.asarray(data.action, np.float64) - vlm["action"]).max())
    if diff > 1e-5:
        raise SystemExit(f"the VLM capture's actions differ from the fitting rollouts' (max |diff| {diff:.3g})")
    meta = dict(data.meta)
    meta.update({"hook": None, "layer": None, "tokens": None})
    return dataclasses.replace(data, hidden=[np.ascontiguousarray(means[:, layer, :])], meta=meta, _validated=False)


def vlm_config(
    feature: str, direction: str, seed: int, success_only: bool, layer: int, method: str = "mean-difference"
):
    """The paper's VLM baseline (``method``: mean-difference or regression) at one layer: the tails
    of the FM rows (same feature, direction, tau, training rows), the gate fitted and evaluated on
    the token mean (the call's one-row block, :mod:`steermap_export.lerobot.vlm`), the shift added
    to every prefix token by the hook (regression: computed once from the token mean, spec §6.4),
    full strength."""
    import dataclasses

    from steermap_export.lerobot.vlm import vlm_hook_path

    cfg = baseline_config(feature, method, direction, seed, success_only)
    return dataclasses.replace(
        cfg,
        target=TargetBinding(hook=vlm_hook_path(layer), layer=layer, tokens=(0,), aggregation="token-mean"),
        data_description=f"VLM layer {layer}: token mean of the prefix pass per frame (fitting rollouts)",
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
    vlm: dict | None = None,
) -> dict:
    """Every row of :data:`.conditions.ROWS` (or ``rows``), both features and directions:
    {(feature, row, direction): path} (a VLM row: the list of its per-layer artifacts). Controls
    are built from the fitted artifacts.

    Fitting is deterministic, so every artifact file already in ``art_dir`` (written atomically by
    an earlier session) is reused as it is, row by row: a run resumed with a row added fits only
    that row. ``done`` lists the (feature, direction) groups an earlier session finished (only
    logged now); ``on_done((feature, direction))`` records each group when all its files exist.
    ``vlm``: the capture of :func:`record_vlm` (needed by the VLM rows)."""
    from steermap_export.fit.baselines import random_direction_control, shuffle_feature_labels, target_mean_control
    from steermap_export.reference import read_file

    art_dir.mkdir(parents=True, exist_ok=True)
    names = [r.name for r in ROWS] if rows is None else list(rows)
    unknown = [r for r in names if r not in {x.name for x in ROWS}]
    if unknown:
        raise ValueError(f"unknown rows {unknown}")
    if any(r in VLM_ROWS for r in names) and vlm is None:
        raise ValueError("the VLM rows need the VLM capture (record_vlm)")
    shuffled = None
    out = {}
    for feature in FEATURES:
        for direction in DIRECTIONS:
            fitted = {}  # row -> artifact (fitted here or read back), for the controls built on it
            reused = []

            def path_of(row, feature=feature, direction=direction):
                return art_dir / artifact_name(feature, row, direction, setting)

            def artifact(row, feature=feature, direction=direction, fitted=fitted):
                """The row's artifact: read back if its file exists, else built (and written if asked for)."""
                nonlocal shuffled
                if row in fitted:
                    return fitted[row]
                p = path_of(row)
                if p.exists():
                    fitted[row] = read_file(p)
                    return fitted[row]
                t = time.time()
                if row == "dimas":
                    art = fit_artifact(
                        data, dimas_config(feature, direction, dimas_solver, seed, success_only, max_tail)
                    )
                elif row == "dimas-exact":
                    art = fit_artifact(
                        data, dimas_config(feature, direction, EXACT_SOLVER, seed, success_only, max_tail)
                    )
                elif row == "target-mean":
                    art = target_mean_control(artifact("dimas"))
                elif row == "dimas-shuffled":
                    if shuffled is None:
                        shuffled = shuffle_feature_labels(data, seed)
                    art = fit_artifact(
                        shuffled, dimas_config(feature, direction, dimas_solver, seed, success_only, max_tail)
                    )
                elif row == "mean-difference":
                    art = fit_artifact(data, baseline_config(feature, "mean-difference", direction, seed, success_only))
                elif row == "random-direction":
                    art = random_direction_control(artifact("mean-difference"), seed)
                elif row == "regression":
                    art = fit_artifact(data, baseline_config(feature, "regression", direction, seed, success_only))
                else:
                    raise ValueError(f"unknown row {row!r}")
                if row in names:
                    art = write_artifact(p, art)
                    log(f"fitted {p.name} in {time.time() - t:.1f} s")
                fitted[row] = art
                return art

            for row in names:
                if row in VLM_ROWS:
                    out[(feature, row, direction)] = _fit_vlm_row(
                        data, vlm, art_dir, feature, row, direction, seed, success_only, reused
                    )
                    continue
                p = path_of(row)
                if p.exists():
                    reused.append(p.name)
                else:
                    artifact(row)
                out[(feature, row, direction)] = p
            if reused:
                log(
                    f"reused {len(reused)} {feature} {direction} artifact(s) of an earlier session"
                    + (" (group finished then)" if (feature, direction) in done else "")
                )
            if on_done is not None:
                on_done((feature, direction))
    return out


def _fit_vlm_row(data, vlm, art_dir, feature, row, direction, seed, success_only, reused) -> list[Path]:
    """One artifact per VLM layer (applied together: :func:`steered_vlm_condition`):
    ``vlm-mean-difference`` and ``vlm-regression`` fitted, ``vlm-random-direction`` the
    mean-difference's per-layer null (each layer's shift replaced by a random direction of the
    same norm, its own random stream, same gate)."""
    from steermap_export.fit.baselines import random_direction_control
    from steermap_export.reference import read_file

    if row not in VLM_ROWS:
        raise ValueError(f"unknown VLM row {row!r}")
    # the null is built on the fitted mean-difference of each layer (fitted here if missing)
    md_paths = (
        _fit_vlm_row(data, vlm, art_dir, feature, "vlm-mean-difference", direction, seed, success_only, [])
        if row == "vlm-random-direction"
        else []
    )
    paths = []
    for layer in range(vlm["means"].shape[1]):
        p = art_dir / vlm_artifact_name(feature, row, direction, layer)
        if p.exists():
            reused.append(p.name)
        else:
            t = time.time()
            if row in ("vlm-mean-difference", "vlm-regression"):
                method = row.removeprefix("vlm-")
                cfg = vlm_config(feature, direction, seed, success_only, layer, method)
                art = fit_artifact(vlm_step_data(data, vlm, layer), cfg)
            else:
                art = random_direction_control(read_file(md_paths[layer]), seed=1000 * seed + layer)
            write_artifact(p, art)
            log(f"fitted {p.name} in {time.time() - t:.1f} s")
        paths.append(p)
    return paths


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


def steered_vlm_condition(policy, pre, post, runs, paths: list[Path], alpha: float, desc: str, on_episode=None):
    """Rollouts steered at every VLM layer at once (one artifact per layer, applied in the prefix
    pass of every chunk: :class:`steermap_export.lerobot.vlm.VLMHooks`) by the native runtime,
    each call checked against the reference, as :func:`steered_condition`.

    The perturbation of an episode is measured over (prefix pass, layer), on the call's block, the
    layer's token mean: mean_dh is the mean ||dh|| over them, i.e. the shift norm ||delta_l||
    where layer l's gate fired and 0 where it did not, averaged over the layers (every prefix
    token moves by the same delta_l; in the VLM's d_V-dimensional space, not the expert's);
    mean_h the mean norm of the token mean; steered_fraction (also the gate firing rate) the
    fraction of (pass, layer) where the gate fired."""
    from tqdm.auto import tqdm

    from steermap_export.lerobot.evaluate import run_condition
    from steermap_export.lerobot.steering import BACKENDS
    from steermap_export.lerobot.vlm import VLMHooks, check_vlm_artifact_fits

    if "native" not in BACKENDS:
        raise SystemExit("the steermap wheel is not installed: scripts/build-python-wheel.sh (or scripts/setup.sh)")
    backends = {}
    for p in paths:
        be = CheckedBackend(BACKENDS["native"](str(p)), BACKENDS["reference"](str(p)))
        layer = check_vlm_artifact_fits(policy, be.manifest)
        if layer in backends:
            raise ValueError(f"two artifacts for VLM layer {layer}")
        backends[layer] = be
    eps, pert, agree = [], [], []
    for i, run in enumerate(tqdm(runs, desc=desc)):
        ag = Agreement()
        with VLMHooks(policy, capture=False, keep_history=False) as vh:
            for layer, be in backends.items():
                be.agreement = ag
                vh.steer(layer, be.apply, alpha)
            eps += run_condition(policy, [run[:2]], preprocessor=pre, postprocessor=post, progress=False)
        n = ag.rows
        frac = ag.rows_steered / n if n else float("nan")
        pert.append(
            {
                "mean_dh": ag.dh_sum / n if n else float("nan"),
                "mean_h": ag.h_sum / n if n else float("nan"),
                "steered_fraction": frac,
                "gate_fire_rate": frac,
            }
        )
        agree.append(ag.summary())
        if on_episode is not None:
            on_episode(i, eps[-1], pert[-1], agree[-1], None)
    return eps, pert, agree
