"""The paper's speed and height steering, end to end, offline (``python examples/paper_demo/run.py``).

Stages (each prints progress; outputs under ``--out``, default ``out/paper-demo``):

1. load the shipped policy (``checkpoint/``, trained by :mod:`.train`; nothing is retrained);
2. record baseline rollouts on the training init states with the expert's layer -2 captured
   (a LeRobotDataset, ``rollouts/``);
3. fit speed and z-displacement artifacts, both directions, with DiMaS (exact OT, ``emd``; the
   paper uses ``pot-lowrank``), mean-difference and ridge regression (``artifacts/``);
4. validate every artifact with the Rust CLI (``steermap validate --deep``) and the wasm build in
   Node (``tests/wasm/validate-files.mjs``);
5. steered rollouts on the held-out init states at alpha = 0.5 for every artifact, with the native
   runtime (the ``steermap`` wheel) as the in-policy backend; every call is also run through the
   Python reference and compared (:class:`.stages.CheckedBackend`);
6. the alpha sweep (0, 0.3, 0.5, 0.7, 1.0) for the DiMaS artifacts;
7. native vs reference: the per-call comparisons of every steered run, summarised;
8. the report: ``report.md``, ``results.json``, box plots per feature, ``alpha-sweep.png``.

The stages are in :mod:`.stages`, the report in :mod:`.report`; :func:`run` runs them in order
(the order of the rollouts is part of the result: keep it).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .envs import HELD_OUT, N_TRAIN_INIT
from .report import fmt_p, plot_features, sweep_plot, write_report
from .stages import (
    DIRECTIONS,
    FEATURES,
    fit_all,
    held_out_runs,
    log,
    record_baseline,
    steered_condition,
    steermap_cli,
    validate_native,
    validate_wasm,
)

SWEEP = (0.0, 0.3, 0.5, 0.7, 1.0)


@dataclass
class Baseline:
    """The unsteered held-out episodes every condition is paired with."""

    episodes: list
    values: dict  # feature -> per-episode values
    success_rate: float


def condition_row(base: Baseline, feature: str, direction: str, method: str, alpha: float, eps, layer: int) -> dict:
    """One row of the report's table: a steered condition against the baseline."""
    from steermap_export.lerobot.evaluate import episode_values, paired_p

    v = episode_values(eps, feature)
    rates = [e.gate_rate(layer) for e in eps]
    rates = [r for r in rates if not np.isnan(r)]
    p = paired_p(base.values[feature], v)
    bm = float(base.values[feature].mean())
    delta = float(v.mean() - bm)
    sign = -1 if direction == "decrease" else 1
    return {
        "feature": feature,
        "method": method,
        "direction": direction,
        "alpha": alpha,
        "success_rate": float(np.mean([e.success for e in eps])),
        "sr_base": base.success_rate,
        "base_mean": bm,
        "mean": float(v.mean()),
        "delta": delta,
        "delta_pct": 100 * delta / bm if bm else float("nan"),
        "p_value": p,
        "gate_fire_rate": float(np.mean(rates)) if rates else None,
        "frames_base": float(np.mean([len(e.frames) for e in base.episodes])),
        "frames": float(np.mean([len(e.frames) for e in eps])),
        "intended_significant": bool(p is not None and p < 0.01 and sign * delta > 0),
    }


def _fresh_out(out: Path) -> None:
    if out.exists() and any(out.iterdir()):
        if not ((out / "results.json").exists() or (out / "rollouts").exists()):
            raise SystemExit(f"{out} exists and is not a previous paper-demo output; choose another --out")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)


def _header(quick: bool, checkpoint: Path) -> dict:
    res: dict = {
        "started": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "quick": quick,
        "machine": f"{os.cpu_count()} CPU cores, torch threads 1",
        "checkpoint": str(checkpoint.name),
    }
    tj = checkpoint / "training.json"
    if tj.exists():
        res["trained_success"] = json.loads(tj.read_text()).get("held_out_success")
    return res


def _record_and_fit(policy, pre, post, out: Path, n_fit: int, res: dict) -> dict:
    log(f"2/8 recording baseline rollouts for fitting ({n_fit} per task, training init states 0..{n_fit - 1})")
    fit_eps = record_baseline(policy, pre, post, out / "rollouts", n_fit)
    res["n_fit_episodes"] = len(fit_eps)
    res["fit_success_rate"] = float(np.mean([e.success for e in fit_eps]))
    log(f"   {len(fit_eps)} episodes, success {100 * res['fit_success_rate']:.0f} %")

    log("3/8 fitting speed and z-displacement artifacts (DiMaS emd, mean-difference, regression; both directions)")
    # the paper fits on successful rollouts; with too few of them (a weak policy, --quick) use all
    res["fit_success_only"] = res["fit_success_rate"] >= 0.3
    return fit_all(out / "rollouts", out / "artifacts", success_only=res["fit_success_only"])


def _validate(cli: Path, paths: list, res: dict) -> None:
    log("4/8 validating with the Rust CLI (--deep) and the wasm build (Node)")
    res["validate_native"] = validate_native(cli, paths)
    res["validate_wasm"] = validate_wasm(paths)
    log(
        f"   native {sum(v['ok'] for v in res['validate_native'].values())}/{len(paths)}, "
        f"wasm {sum(v['ok'] for v in res['validate_wasm'].values())}/{len(paths)}"
    )


def _steer_at_half(policy, pre, post, arts: dict, n_eval: int, res: dict):
    """The baseline and every artifact at alpha 0.5: (runs, baseline, conditions per feature, call logs)."""
    from steermap_export.lerobot.evaluate import episode_values, run_condition

    log(f"5/8 baseline and steered rollouts at alpha 0.5 on held-out init states ({n_eval} per task)")
    runs = held_out_runs(n_eval)
    res["n_eval_episodes"] = len(runs)
    eps = run_condition(policy, runs, preprocessor=pre, postprocessor=post, desc="baseline")
    base = Baseline(eps, {f: episode_values(eps, f) for f in FEATURES}, float(np.mean([e.success for e in eps])))
    res["baseline"] = {"success_rate": base.success_rate, **{f: float(base.values[f].mean()) for f in FEATURES}}
    conditions = {f: {"baseline": base.episodes} for f in FEATURES}
    rows, logs = [], {}
    for (feature, method, direction), path in arts.items():
        name = f"{method} {direction}"
        eps, checked, layer = steered_condition(policy, pre, post, runs, path, 0.5, f"{feature} {name} a=0.5")
        conditions[feature][name] = eps
        logs[(feature, method, direction, 0.5)] = (path, checked)
        r = condition_row(base, feature, direction, method, 0.5, eps, layer)
        rows.append(r)
        log(
            f"   {feature} {name}: SR {100 * r['success_rate']:.0f} %, change {r['delta_pct']:+.1f} %, "
            f"p {fmt_p(r['p_value'])}"
        )
    res["rows"] = rows
    return runs, base, conditions, logs


def _sweep(policy, pre, post, arts: dict, runs, base: Baseline, sweep_alphas, logs: dict, res: dict) -> dict:
    """DiMaS at every alpha of the sweep (0 is the baseline itself, 0.5 is reused from stage 5)."""
    log(f"6/8 alpha sweep {list(sweep_alphas)} (DiMaS)")
    sweep = {}
    for feature in FEATURES:
        for direction in DIRECTIONS:
            pts = []
            path = arts[(feature, "dimas", direction)]
            for a in sweep_alphas:
                if a == 0.0:
                    r = condition_row(base, feature, direction, "dimas", 0.0, base.episodes, layer=-1)
                elif a == 0.5:
                    r = next(
                        x
                        for x in res["rows"]
                        if (x["feature"], x["method"], x["direction"]) == (feature, "dimas", direction)
                    )
                else:
                    eps, checked, layer = steered_condition(
                        policy, pre, post, runs, path, a, f"{feature} dimas {direction} a={a:g}"
                    )
                    logs[(feature, "dimas", direction, a)] = (path, checked)
                    r = condition_row(base, feature, direction, "dimas", a, eps, layer)
                pts.append({k: r[k] for k in ("alpha", "success_rate", "mean", "delta_pct", "p_value", "frames")})
            sweep[f"{feature}|{direction}"] = pts
    res["sweep"] = sweep
    return sweep


def _agreement(logs: dict, res: dict) -> None:
    log(f"7/8 native vs reference on every steered call ({len(logs)} steered runs)")
    agreement = {}
    for (_feature, _method, _direction, a), (path, checked) in logs.items():
        agreement[f"{path.name}@{a:g}"] = checked.summary()
    res["agreement"] = agreement
    log(
        f"   {sum(x['calls'] for x in agreement.values())} calls, max |diff| "
        f"{max(x['max_abs_diff'] for x in agreement.values()):.1e}, all agree: "
        f"{all(x['agree'] for x in agreement.values())}"
    )


def run(
    out: Path,
    quick: bool = False,
    n_fit: int | None = None,
    n_eval: int | None = None,
    checkpoint: Path | None = None,
    sweep_alphas=SWEEP,
) -> dict:
    """Every stage in order; returns (and writes to ``out/results.json``) the results."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(1)
    from .policy import CHECKPOINT, load_policy

    t0 = time.time()
    n_fit = n_fit or (3 if quick else N_TRAIN_INIT)
    n_eval = n_eval or (2 if quick else len(HELD_OUT))
    checkpoint = Path(checkpoint or CHECKPOINT)
    _fresh_out(out)
    cli = steermap_cli()
    if cli is None:
        raise SystemExit(
            "steermap CLI not found: build it (scripts/setup.sh or cargo build --release) or set STEERMAP_CLI"
        )
    res = _header(quick, checkpoint)

    log("1/8 loading the shipped policy")
    policy, pre, post = load_policy(checkpoint)
    arts = _record_and_fit(policy, pre, post, out, n_fit, res)
    _validate(cli, list(arts.values()), res)
    runs, base, conditions, logs = _steer_at_half(policy, pre, post, arts, n_eval, res)
    sweep = _sweep(policy, pre, post, arts, runs, base, sweep_alphas, logs, res)
    for env, _ in runs:
        env.close()
    _agreement(logs, res)

    log("8/8 writing the report")
    plot_features(conditions, out)
    sweep_plot(sweep, out / "alpha-sweep.png")
    res["wall_s"] = time.time() - t0
    (out / "results.json").write_text(json.dumps(res, indent=2, default=str))
    rep = write_report(out, res)
    log(f"done in {res['wall_s']:.0f} s: {rep}")
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="examples/paper_demo/run.py", description=__doc__.split("\n")[0])
    p.add_argument("--out", default="out/paper-demo")
    p.add_argument("--quick", action="store_true", help="few episodes (the CI test)")
    p.add_argument("--fit-episodes", type=int, default=None, help="baseline rollouts per task for fitting")
    p.add_argument("--eval-episodes", type=int, default=None, help="held-out init states per task (<= 10)")
    p.add_argument("--checkpoint", default=None)
    a = p.parse_args(argv)
    res = run(
        Path(a.out),
        quick=a.quick,
        n_fit=a.fit_episodes,
        n_eval=a.eval_episodes,
        checkpoint=Path(a.checkpoint) if a.checkpoint else None,
        sweep_alphas=(0.0, 0.5, 1.0) if a.quick else SWEEP,
    )
    ok = (
        all(v["ok"] for v in res["validate_native"].values())
        and all(v["ok"] for v in res["validate_wasm"].values())
        and all(x["agree"] for x in res["agreement"].values())
    )
    return 0 if ok else 1
