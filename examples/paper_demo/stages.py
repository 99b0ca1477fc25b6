"""The paper demo's stages: record, fit, validate (Rust CLI, wasm), steer, native-vs-reference.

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
    "LoggingBackend",
    "artifact_name",
    "fit_all",
    "fit_config",
    "held_out_runs",
    "log",
    "native_agreement",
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


class LoggingBackend:
    """Wraps a steering backend and keeps (step, input block, output block, steered) per call."""

    def __init__(self, inner):
        self.inner = inner
        self.manifest = inner.manifest
        self.calls: list[tuple[int, np.ndarray, np.ndarray, list[int], float]] = []

    def apply(self, step, block, n_tokens, alpha):
        x = np.array(block, dtype=np.float32, copy=True)
        out, steered = self.inner.apply(step, block, n_tokens, alpha)
        self.calls.append(
            (
                int(step),
                x,
                np.asarray(out, dtype=np.float32).reshape(x.shape).copy(),
                [int(p) for p in steered],
                float(alpha),
            )
        )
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
    from steermap_export.lerobot.evaluate import run_condition
    from steermap_export.lerobot.steering import load_steering

    plan = load_steering(policy, path, alpha=alpha)
    plan.backend = LoggingBackend(plan.backend)
    eps = run_condition(policy, runs, steering=plan, preprocessor=pre, postprocessor=post, desc=desc)
    return eps, plan.backend.calls, plan.layer


def native_agreement(cli: Path, path: Path, calls, work: Path) -> dict:
    """Re-run every logged call through ``steermap apply`` (one [calls, n_tokens, d] tensor per step)."""
    from safetensors.numpy import load_file, save_file

    work.mkdir(parents=True, exist_ok=True)
    alphas = {c[4] for c in calls}
    assert len(alphas) <= 1, alphas
    alpha = alphas.pop() if alphas else 0.5
    max_diff, max_rel, n_calls, mismatched_sets = 0.0, 0.0, 0, 0
    for m in sorted({c[0] for c in calls}):
        sel = [c for c in calls if c[0] == m]
        x = np.stack([c[1] for c in sel]).astype(np.float32)
        ref = np.stack([c[2] for c in sel])
        inp, outp = work / f"in-{m}.safetensors", work / f"out-{m}.safetensors"
        save_file({"hidden": x}, str(inp))
        r = subprocess.run(
            [
                str(cli),
                "apply",
                str(path),
                "--input",
                str(inp),
                "--output",
                str(outp),
                "--step",
                str(m),
                "--alpha",
                repr(alpha),
            ],
            capture_output=True,
            text=True,
        )
        if r.returncode != 0:
            raise RuntimeError(f"steermap apply failed: {r.stderr.strip()}")
        got = load_file(str(outp))
        if ref.size:
            d = np.abs(got["hidden"].astype(np.float64) - ref)
            max_diff = max(max_diff, float(d.max()))
            max_rel = max(max_rel, float((d / np.maximum(1.0, np.abs(ref))).max()))
        mask = got["steered"].astype(bool)
        for k, c in enumerate(sel):
            if sorted(np.flatnonzero(mask[k]).tolist()) != sorted(c[3]):
                mismatched_sets += 1
        n_calls += len(sel)
        inp.unlink()
        outp.unlink()
    n_steered = sum(1 for c in calls if c[3])
    # the runtimes may round the blend (1 - a) h + a y differently by an f32 ulp; allow a few
    return {
        "calls": n_calls,
        "calls_with_steering": n_steered,
        "max_abs_diff": max_diff,
        "max_rel_diff": max_rel,
        "steered_set_mismatches": mismatched_sets,
        "alpha": alpha,
        "agree": mismatched_sets == 0 and max_rel <= 1e-6,
    }
