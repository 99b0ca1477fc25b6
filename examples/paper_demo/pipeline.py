"""The paper's speed and height protocol, end to end, offline (``python examples/paper_demo/run.py``).

Per policy seed (``checkpoints/seed<N>``, trained by :mod:`.train`; nothing is retrained here):

1. load the shipped policy;
2. record rollouts on the training init states with the expert's layer -2 captured (``rollouts/``);
3. fit every row of :data:`.conditions.ROWS` for speed and z-displacement, both directions:
   DiMaS with the paper's low-rank Sinkhorn (primary), DiMaS with exact OT, the target-mean
   control, DiMaS on shuffled labels (null), FM mean-difference, a random direction with its
   norm (null), FM regression (``artifacts/``); Setting 3: DiMaS fitted on lift rollouts only;
4. validate every artifact with the Rust CLI (``steermap validate --deep``) and the wasm build;
5. held-out rollouts: the baseline, every artifact (native runtime in the loop, every call
   checked against the Python reference, per-episode ||dh||), the prompt baselines, and the
   Setting 3 artifacts on place;
6. ``episodes.csv`` (one line per episode), then :func:`.stats.table` on it (``table.md``,
   ``table.json``: Holm over every test), ``results.json`` and ``report.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np

from .conditions import (
    DIMAS_SOLVER,
    DIRECTIONS,
    FEATURES,
    MAX_TAIL_SAMPLES,
    PROMPTS,
    QUICK_MAX_TAIL_SAMPLES,
    ROW,
    ROWS,
    SETTINGS,
)
from .envs import HELD_OUT, N_TRAIN_INIT
from .stages import (
    fit_rows,
    held_out_runs,
    log,
    record_baseline,
    steered_condition,
    steermap_cli,
    task_rows,
    validate_native,
    validate_wasm,
)
from .stats import baseline_summary, markdown, read_csv, table, write_csv

FULL = {
    "seeds": (0, 1, 2),
    "n_fit": N_TRAIN_INIT,
    "n_eval": len(HELD_OUT),
    "settings": (2, 3),
    "max_tail": MAX_TAIL_SAMPLES,
}
QUICK = {"seeds": (0,), "n_fit": 6, "n_eval": 3, "settings": (2,), "max_tail": QUICK_MAX_TAIL_SAMPLES}


def episode_record(
    ep,
    *,
    seed: int,
    setting: int,
    feature="",
    direction="",
    row="baseline",
    kind="",
    alpha=0.0,
    task="",
    init_state=-1,
    layer=None,
    pert=None,
) -> dict:
    from steermap_export.data.features import episode_speed, episode_z_displacement

    a = ep.actions
    z = episode_z_displacement(a)
    g = ep.gate_rate(layer) if layer is not None else float("nan")
    p = pert or {}
    return {
        "policy_seed": seed,
        "setting": setting,
        "feature": feature,
        "direction": direction,
        "row": row,
        "kind": kind,
        "alpha": float(alpha),
        "task": task,
        "init_state": int(init_state),
        "env_seed": int(ep.seed),
        "success": bool(ep.success),
        "frames": float(len(ep.frames)),
        "speed": episode_speed(a),
        "z_sum": z,
        "z_per_frame": z / len(ep.frames) if ep.frames else float("nan"),
        "gate_fire_rate": g,
        "mean_dh": p.get("mean_dh", float("nan")),
        "mean_h": p.get("mean_h", float("nan")),
        "steered_fraction": p.get("steered_fraction", float("nan")),
    }


def _fresh_out(out: Path) -> None:
    if out.exists() and any(out.iterdir()):
        if not ((out / "results.json").exists() or any(out.glob("seed*"))):
            raise SystemExit(f"{out} exists and is not a previous paper-demo output; choose another --out")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)


def run_seed(
    seed: int,
    out: Path,
    cli: Path,
    n_fit: int,
    n_eval: int,
    rows,
    settings,
    prompts: bool,
    res: dict,
    checkpoints=None,
    max_tail: int = MAX_TAIL_SAMPLES,
    dimas_solver: str = DIMAS_SOLVER,
):
    """Everything for one policy seed; returns its per-episode records."""
    from steermap_export.lerobot.dataset_io import load_step_data
    from steermap_export.lerobot.evaluate import run_condition

    from .policy import checkpoint_of, load_policy
    from .stages import LAYER

    sres = res["seeds"][str(seed)] = {}
    sdir = out / f"seed{seed}"
    ck = checkpoint_of(seed, checkpoints)
    if not (ck / "model.safetensors").exists():
        raise SystemExit(
            f"no policy for seed {seed} at {ck}: train it with "
            f"`cd examples && python -m paper_demo.train --seed {seed}` (see docs/paper-demo.md)"
        )
    log(f"[seed {seed}] 1/5 loading {ck}")
    policy, pre, post = load_policy(ck)

    log(f"[seed {seed}] 2/5 recording rollouts for fitting ({n_fit} per task, training init states 0..{n_fit - 1})")
    fit_eps = record_baseline(policy, pre, post, sdir / "rollouts", n_fit)
    sres["fit_episodes"] = len(fit_eps)
    sres["fit_success_rate"] = float(np.mean([e.success for e in fit_eps]))
    # the authors' code fits on successful rollouts; with too few of them (--quick) use all
    success_only = sres["fit_success_rate"] >= 0.3
    sres["fit_success_only"] = success_only
    log(f"   {len(fit_eps)} episodes, success {100 * sres['fit_success_rate']:.0f} %")

    log(f"[seed {seed}] 3/5 fitting {len(rows)} rows x {len(FEATURES)} features x 2 directions")
    data = load_step_data(sdir / "rollouts", layer=LAYER)
    t = time.time()
    arts = {
        (2, *k): v
        for k, v in fit_rows(data, sdir / "artifacts", seed, success_only, rows, 2, max_tail, dimas_solver).items()
    }
    if 3 in settings:
        lift = task_rows(data, "pick up the red cube")
        arts |= {
            (3, *k): v
            for k, v in fit_rows(
                lift, sdir / "artifacts", seed, success_only, ["dimas"], 3, max_tail, dimas_solver
            ).items()
        }
    sres["fit_seconds"] = time.time() - t

    log(f"[seed {seed}] 4/5 validating {len(arts)} artifacts (Rust CLI --deep, wasm in Node)")
    paths = list(arts.values())
    sres["validate_native"] = validate_native(cli, paths)
    sres["validate_wasm"] = validate_wasm(paths)
    log(
        f"   native {sum(v['ok'] for v in sres['validate_native'].values())}/{len(paths)}, "
        f"wasm {sum(v['ok'] for v in sres['validate_wasm'].values())}/{len(paths)}"
    )

    log(f"[seed {seed}] 5/5 held-out rollouts ({n_eval} per task, {2 * n_eval} pairs per condition)")
    runs = held_out_runs(n_eval)
    recs = []
    eps = run_condition(policy, [r[:2] for r in runs], preprocessor=pre, postprocessor=post, desc="baseline")
    for ep, r in zip(eps, runs, strict=True):
        recs.append(episode_record(ep, seed=seed, setting=2, task=r[2], init_state=r[3]))
    log(f"   baseline success {100 * np.mean([e.success for e in eps]):.0f} %")
    agreement = sres["agreement"] = {}
    for (setting, feature, row, direction), path in arts.items():
        rr = [r for r in runs if setting == 2 or r[2] == "place"]
        spec = ROW[row]
        eps, pert, ag, layer = steered_condition(
            policy, pre, post, rr, path, spec.alpha, f"s{seed} {feature} {row} {direction} (setting {setting})"
        )
        for ep, r, pr in zip(eps, rr, pert, strict=True):
            recs.append(
                episode_record(
                    ep,
                    seed=seed,
                    setting=setting,
                    feature=feature,
                    direction=direction,
                    row=row,
                    kind=spec.kind,
                    alpha=spec.alpha,
                    task=r[2],
                    init_state=r[3],
                    layer=layer,
                    pert=pr,
                )
            )
        agreement[path.name] = ag.summary()
    if prompts:
        for (feature, direction), suffix in PROMPTS.items():
            eps = run_condition(
                policy,
                [r[:2] for r in runs],
                task_suffix=suffix,
                preprocessor=pre,
                postprocessor=post,
                desc=f"s{seed} prompt{suffix}",
            )
            for ep, r in zip(eps, runs, strict=True):
                recs.append(
                    episode_record(
                        ep,
                        seed=seed,
                        setting=2,
                        feature=feature,
                        direction=direction,
                        row=f"prompt:{suffix.strip()}",
                        kind="prompt",
                        task=r[2],
                        init_state=r[3],
                    )
                )
    for env, *_ in runs:
        env.close()
    tj = ck / "training.json"
    sres["training"] = json.loads(tj.read_text()) if tj.exists() else None
    n_calls = sum(x["calls"] for x in agreement.values())
    log(
        f"   native vs reference: {n_calls} calls, max |diff| "
        f"{max((x['max_abs_diff'] for x in agreement.values()), default=0):.1e}, all agree: "
        f"{all(x['agree'] for x in agreement.values())}"
    )
    return recs


def run(
    out: Path,
    seeds,
    n_fit: int,
    n_eval: int,
    rows=None,
    settings=(2, 3),
    prompts: bool = True,
    quick: bool = False,
    checkpoints=None,
    max_tail: int = MAX_TAIL_SAMPLES,
    dimas_solver: str = DIMAS_SOLVER,
) -> dict:
    """Every stage for every seed; writes ``episodes.csv``, ``table.*``, ``results.json`` and ``report.md``."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(1)
    from .report import write_report

    t0 = time.time()
    rows = [r.name for r in ROWS] if rows is None else list(rows)
    _fresh_out(out)
    cli = steermap_cli()
    if cli is None:
        raise SystemExit(
            "steermap CLI not found: build it (scripts/setup.sh or cargo build --release) or set STEERMAP_CLI"
        )
    res: dict = {
        "started": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "quick": quick,
        "machine": f"{os.cpu_count()} CPU cores, torch threads 1",
        "policy_seeds": list(seeds),
        "n_fit_per_task": n_fit,
        "n_eval_per_task": n_eval,
        "rows": rows,
        "max_tail_samples": max_tail,
        "dimas_solver": dimas_solver,
        "settings": {str(s): SETTINGS[s] for s in settings},
        "seeds": {},
    }
    recs = []
    for seed in seeds:
        recs += run_seed(
            seed, out, cli, n_fit, n_eval, rows, settings, prompts, res, checkpoints, max_tail, dimas_solver
        )
        write_csv(out / "episodes.csv", recs)  # after every seed: a partial run keeps its data
    # the table is computed from the CSV as written, so stats.py reproduces it exactly
    back = read_csv(out / "episodes.csv")
    tab, base = table(back), baseline_summary(back)
    (out / "table.json").write_text(json.dumps({"baseline": base, "rows": tab}, indent=2))
    (out / "table.md").write_text(markdown(tab, base))
    res["baseline"] = base
    res["table"] = tab
    res["wall_s"] = time.time() - t0
    (out / "results.json").write_text(json.dumps(res, indent=2, default=str))
    write_report(res, out)
    log(f"done in {res['wall_s']:.0f} s: {out / 'report.md'}")
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="examples/paper_demo/run.py", description=__doc__.split("\n")[0])
    p.add_argument("--out", default="out/paper-demo")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help=f"one seed, few episodes ({QUICK})")
    mode.add_argument("--full", action="store_true", help=f"the committed run ({FULL})")
    p.add_argument("--seeds", default=None, help="comma-separated policy seeds (checkpoints/seed<N>)")
    p.add_argument("--fit-episodes", type=int, default=None, help="fitting rollouts per task")
    p.add_argument(
        "--eval-episodes", type=int, default=None, help=f"held-out init states per task (<= {len(HELD_OUT)})"
    )
    p.add_argument("--rows", default=None, help="comma-separated rows of conditions.ROWS (default: all)")
    p.add_argument("--settings", default=None, help="comma-separated settings (2, 3)")
    p.add_argument("--no-prompts", action="store_true")
    p.add_argument("--max-tail-samples", type=int, default=None, help="OT samples per tail (DiMaS rows)")
    p.add_argument(
        "--dimas-solver",
        default=DIMAS_SOLVER,
        help=f"override the primary DiMaS row's solver for this run (default {DIMAS_SOLVER}; the report says so)",
    )
    p.add_argument("--checkpoints", default=None, help="folder of seed<N>/ checkpoints (default: the shipped ones)")
    a = p.parse_args(argv)
    cfg = dict(QUICK if a.quick else FULL)
    if a.seeds:
        cfg["seeds"] = tuple(int(s) for s in a.seeds.split(","))
    if a.fit_episodes:
        cfg["n_fit"] = a.fit_episodes
    if a.eval_episodes:
        cfg["n_eval"] = min(a.eval_episodes, len(HELD_OUT))
    if a.max_tail_samples:
        cfg["max_tail"] = a.max_tail_samples
    if a.settings:
        cfg["settings"] = tuple(int(s) for s in a.settings.split(","))
    res = run(
        Path(a.out),
        cfg["seeds"],
        cfg["n_fit"],
        cfg["n_eval"],
        rows=a.rows.split(",") if a.rows else None,
        settings=cfg["settings"],
        prompts=not a.no_prompts,
        quick=a.quick,
        checkpoints=Path(a.checkpoints) if a.checkpoints else None,
        max_tail=cfg["max_tail"],
        dimas_solver=a.dimas_solver,
    )
    ok = all(
        all(v["ok"] for v in s["validate_native"].values())
        and all(v["ok"] for v in s["validate_wasm"].values())
        and all(x["agree"] for x in s["agreement"].values())
        for s in res["seeds"].values()
    )
    return 0 if ok else 1


__all__ = ["DIRECTIONS", "FULL", "QUICK", "main", "run"]
