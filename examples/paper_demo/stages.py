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
    METHODS,
    FitConfig,
    SolverConfig,
    SplitConfig,
    StorageConfig,
    TailConfig,
    fit_artifact,
    write_artifact,
)
from steermap_export.native import find_cli, find_node

from .envs import HELD_OUT, TASKS, DemoEnv, seed_of

FEATURES = ("speed", "z-displacement")
LAYER = -2
#: the git checkout this example lives in (its Rust build, wasm build and Node scripts)
REPO = Path(__file__).resolve().parents[2]

__all__ = [
    "DIRECTIONS",
    "FEATURES",
    "LAYER",
    "METHODS",
    "REPO",
    "Agreement",
    "CheckedBackend",
    "artifact_name",
    "fit_all",
    "fit_config",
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


def artifact_name(feature: str, method: str, direction: str) -> str:
    return f"{feature}-{method}-{direction}.steer.safetensors"


class Agreement:
    """Native vs reference over the calls of one steered run."""

    def __init__(self) -> None:
        self.calls = 0
        self.calls_with_steering = 0
        self.max_abs_diff = 0.0
        self.max_rel_diff = 0.0
        self.steered_set_mismatches = 0
        self.alphas: set[float] = set()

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


def fit_config(feature: str, method: str, direction: str, seed: int = 0, success_only: bool = True) -> FitConfig:
    """The paper's fit, with exact OT (``emd``) on at most 600 samples per tail for DiMaS."""
    kw = {}
    if method == "dimas":
        kw = dict(solver=SolverConfig("emd"), storage=StorageConfig(plan=True), tails=TailConfig(max_samples=600))
    return FitConfig(
        feature=feature,
        direction=direction,
        method=method,
        seed=seed,
        split=SplitConfig(success_only=success_only),
        **kw,
    )


def fit_all(rollouts: Path, art_dir: Path, seed: int = 0, success_only: bool = True) -> dict:
    from steermap_export.lerobot.dataset_io import load_step_data

    data = load_step_data(rollouts, layer=LAYER)
    art_dir.mkdir(parents=True, exist_ok=True)
    out = {}
    for feature in FEATURES:
        for method in METHODS:
            for direction in DIRECTIONS:
                t = time.time()
                art = fit_artifact(data, fit_config(feature, method, direction, seed, success_only))
                path = art_dir / artifact_name(feature, method, direction)
                write_artifact(path, art)
                out[(feature, method, direction)] = path
                log(f"fitted {path.name} in {time.time() - t:.1f} s")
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


def held_out_runs(n_per_task: int):
    return [(DemoEnv(t), seed_of(t, HELD_OUT[i])) for t in TASKS for i in range(n_per_task)]


def steered_condition(policy, pre, post, runs, path: Path, alpha: float, desc: str):
    """Rollouts steered by the native runtime (the ``steermap`` wheel), each call checked against
    the reference: (episodes, :class:`Agreement`, layer)."""
    from steermap_export.lerobot.evaluate import run_condition
    from steermap_export.lerobot.steering import BACKENDS, load_steering

    if "native" not in BACKENDS:
        raise SystemExit("the steermap wheel is not installed: scripts/build-python-wheel.sh (or scripts/setup.sh)")
    plan = load_steering(policy, path, alpha=alpha, backend="native")
    plan.backend = CheckedBackend(plan.backend, BACKENDS["reference"](str(path)))
    eps = run_condition(policy, runs, steering=plan, preprocessor=pre, postprocessor=post, desc=desc)
    return eps, plan.backend.agreement, plan.layer
