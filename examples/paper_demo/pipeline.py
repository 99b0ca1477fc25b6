"""The paper's speed and height protocol, end to end, offline (``python examples/paper_demo/run.py``).

Per policy seed (``checkpoints/seed<N>``, trained by :mod:`.train`; nothing is retrained here):

1. load the shipped policy;
2. record rollouts on the training init states with the expert's layer -2 captured (``rollouts/``);
3. fit every row of :data:`.conditions.ROWS` for speed and z-displacement, both directions:
   DiMaS with the paper's low-rank Sinkhorn (primary), DiMaS with exact OT, the target-mean
   control, DiMaS on shuffled labels (null), FM mean-difference, a random direction with its
   norm (null), FM regression (``artifacts/``), and the paper's VLM mean-difference (one artifact
   per VLM layer, fitted on the VLM's token-averaged prefix states of the same rollouts, captured
   by a second deterministic pass over the same runs: ``vlm-rollouts.npz``); Setting 3: DiMaS
   fitted on lift rollouts only;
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
    VLM_ROWS,
)
from .envs import HELD_OUT, N_TRAIN_INIT
from .stages import (
    fit_rows,
    held_out_runs,
    load_vlm_capture,
    log,
    record_baseline,
    record_vlm,
    steered_condition,
    steered_vlm_condition,
    steermap_cli,
    task_rows,
    validate_native,
    validate_wasm,
)
from .stats import baseline_summary, contrasts, markdown, read_csv, table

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
    p = pert or {}
    # the VLM rows' gate is per (prefix pass, layer), reported in pert; the FM rows' per (frame, step)
    g = p["gate_fire_rate"] if "gate_fire_rate" in p else (ep.gate_rate(layer) if layer is not None else float("nan"))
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
        if not ((out / "results.json").exists() or (out / "run-config.json").exists() or any(out.glob("seed*"))):
            raise SystemExit(f"{out} exists and is not a previous paper-demo output; choose another --out")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)


def unit_key(r: dict) -> tuple:
    """One unit of the run's work, an episode: (policy seed, setting, feature, direction, row,
    task, held-out init state). Every unit appears once in ``episodes.csv``."""
    return (
        int(r["policy_seed"]),
        int(r["setting"]),
        r["feature"],
        r["direction"],
        r["row"],
        r["task"],
        int(r["init_state"]),
    )


class Stopped(Exception):
    """Raised when a session has run its ``max_episodes`` (the run goes on with ``--resume``)."""


class Ledger:
    """The run's record of finished work, kept on disk as it happens so that ``--resume`` can
    skip it: ``episodes.csv`` (one line per finished episode, appended and flushed when it ends)
    and ``agreement.jsonl`` (the native-vs-reference summary of each steered episode, written
    just before its CSV line). A killed session loses at most the episode it was running."""

    def __init__(self, out: Path, resume: bool, max_episodes: int | None = None):
        from .stats import read_complete_csv

        self.csv = out / "episodes.csv"
        self.agreement_path = out / "agreement.jsonl"
        self.records = read_complete_csv(self.csv) if resume else []
        self.done = {unit_key(r) for r in self.records}
        self.agreement: dict[str, dict[str, dict]] = {}  # artifact -> unit -> summary
        if resume and self.agreement_path.exists():
            for line in self.agreement_path.read_text().splitlines():
                try:
                    d = json.loads(line)
                except json.JSONDecodeError:  # a line cut by a kill
                    continue
                self.agreement.setdefault(d["artifact"], {})[json.dumps(d["unit"])] = d["summary"]
        self.resumed = len(self.records)
        self.new = 0
        self.max_episodes = max_episodes

    def todo(self, keys: list[tuple]) -> list[int]:
        return [i for i, k in enumerate(keys) if k not in self.done]

    def add(self, rec: dict, artifact: str | None = None, agreement: dict | None = None) -> None:
        from .stats import append_csv

        key = unit_key(rec)
        if artifact is not None:
            self.agreement.setdefault(artifact, {})[json.dumps(list(key))] = agreement
            with open(self.agreement_path, "a") as f:
                f.write(json.dumps({"artifact": artifact, "unit": list(key), "summary": agreement}) + "\n")
        append_csv(self.csv, [rec])
        self.records.append(rec)
        self.done.add(key)
        self.new += 1
        if self.max_episodes is not None and self.new >= self.max_episodes:
            raise Stopped(f"{self.new} new episodes this session")

    def agreement_of(self, artifact: str) -> dict:
        from .stages import Agreement

        return Agreement.merge(list(self.agreement.get(artifact, {}).values()))


def _progress(sdir: Path) -> dict:
    f = sdir / "progress.json"
    return json.loads(f.read_text()) if f.exists() else {}


def _save_progress(sdir: Path, prog: dict) -> None:
    sdir.mkdir(parents=True, exist_ok=True)
    tmp = sdir / "progress.json.tmp"
    tmp.write_text(json.dumps(prog, indent=2))
    tmp.replace(sdir / "progress.json")  # atomic: a kill leaves the old or the new file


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
    ledger: Ledger | None = None,
):
    """Everything for one policy seed; its episodes go to ``ledger`` (units already there are
    skipped, so an interrupted run goes on where it stopped). Returns the seed's records."""
    from steermap_export.lerobot.dataset_io import load_step_data
    from steermap_export.lerobot.evaluate import run_condition

    from .policy import checkpoint_of, load_policy
    from .stages import LAYER

    ledger = ledger or Ledger(out, resume=False)
    sres = res["seeds"][str(seed)] = {}
    sdir = out / f"seed{seed}"
    prog = _progress(sdir)
    ck = checkpoint_of(seed, checkpoints)
    if not (ck / "model.safetensors").exists():
        raise SystemExit(
            f"no policy for seed {seed} at {ck}: train it with "
            f"`cd examples && python -m paper_demo.train --seed {seed}` (see docs/paper-demo.md)"
        )
    log(f"[seed {seed}] 1/5 loading {ck}")
    policy, pre, post = load_policy(ck)

    if "fit" in prog:
        log(f"[seed {seed}] 2/5 fitting rollouts: recorded by an earlier session ({sdir / 'rollouts'})")
    else:
        log(f"[seed {seed}] 2/5 recording rollouts for fitting ({n_fit} per task, training init states 0..{n_fit - 1})")
        fit_eps = record_baseline(policy, pre, post, sdir / "rollouts", n_fit)
        rate = float(np.mean([e.success for e in fit_eps]))
        # the authors' code fits on successful rollouts; with too few of them (--quick) use all
        prog["fit"] = {"fit_episodes": len(fit_eps), "fit_success_rate": rate, "fit_success_only": rate >= 0.3}
        _save_progress(sdir, prog)
    sres.update(prog["fit"])
    success_only = sres["fit_success_only"]
    log(f"   {sres['fit_episodes']} episodes, success {100 * sres['fit_success_rate']:.0f} %")

    vlm = None
    if any(r in VLM_ROWS for r in rows):
        vpath = sdir / "vlm-rollouts.npz"
        if "vlm_fit" in prog and vpath.exists():
            log(f"[seed {seed}] 2/5 VLM capture of the fitting rollouts: recorded by an earlier session ({vpath})")
            vlm = load_vlm_capture(vpath)
        else:
            log(f"[seed {seed}] 2/5 VLM capture: the same {n_fit} runs per task again, every VLM layer's token mean")
            t = time.time()
            vlm = record_vlm(policy, pre, post, vpath, n_fit)
            prog["vlm_fit"] = {
                "frames": len(vlm["means"]),
                "vlm_layers": int(vlm["means"].shape[1]),
                "prefix_lengths": [int(x) for x in vlm["prefix_lengths"]],
                "seconds": round(time.time() - t, 1),
            }
            _save_progress(sdir, prog)
        sres["vlm_capture"] = prog["vlm_fit"]

    log(f"[seed {seed}] 3/5 fitting {len(rows)} rows x {len(FEATURES)} features x 2 directions")
    data = load_step_data(sdir / "rollouts", layer=LAYER)
    t = time.time()
    fitted = {tuple(g) for g in prog.get("fitted", [])}

    def group_done(setting):
        def mark(group):
            if [setting, *group] not in prog.setdefault("fitted", []):
                prog["fitted"].append([setting, *group])
                _save_progress(sdir, prog)

        return mark

    def done_in(setting):
        return {(f, d) for s, f, d in fitted if s == setting}

    art_dir = sdir / "artifacts"
    arts = {
        (2, *k): v
        for k, v in fit_rows(
            data, art_dir, seed, success_only, rows, 2, max_tail, dimas_solver, done_in(2), group_done(2), vlm
        ).items()
    }
    if 3 in settings:
        lift = task_rows(data, "pick up the red cube")
        arts |= {
            (3, *k): v
            for k, v in fit_rows(
                lift, art_dir, seed, success_only, ["dimas"], 3, max_tail, dimas_solver, done_in(3), group_done(3)
            ).items()
        }
    prog["fit_seconds"] = prog.get("fit_seconds", 0.0) + time.time() - t
    _save_progress(sdir, prog)
    sres["fit_seconds"] = prog["fit_seconds"]

    # a VLM row is one artifact per VLM layer, applied together; its agreement is kept under one name
    paths = [p for v in arts.values() for p in (v if isinstance(v, list) else [v])]
    agreement_names = [vlm_group_name(v) if isinstance(v, list) else v.name for v in arts.values()]
    log(f"[seed {seed}] 4/5 validating {len(paths)} artifacts (Rust CLI --deep, wasm in Node)")
    sres["validate_native"] = validate_native(cli, paths)
    sres["validate_wasm"] = validate_wasm(paths)
    log(
        f"   native {sum(v['ok'] for v in sres['validate_native'].values())}/{len(paths)}, "
        f"wasm {sum(v['ok'] for v in sres['validate_wasm'].values())}/{len(paths)}"
    )
    tj = ck / "training.json"
    sres["training"] = json.loads(tj.read_text()) if tj.exists() else None

    log(f"[seed {seed}] 5/5 held-out rollouts ({n_eval} per task, {2 * n_eval} pairs per condition)")
    runs = held_out_runs(n_eval)
    first = len(ledger.records)

    def rec_of(ep, r, **kw):
        return episode_record(ep, seed=seed, task=r[2], init_state=r[3], **kw)

    def keys(rr, **kw):
        return [unit_key({"policy_seed": seed, "task": r[2], "init_state": r[3], **kw}) for r in rr]

    try:
        base = {"setting": 2, "feature": "", "direction": "", "row": "baseline"}
        todo = ledger.todo(keys(runs, **base))
        for i in todo:
            (ep,) = run_condition(policy, [runs[i][:2]], preprocessor=pre, postprocessor=post, progress=False)
            ledger.add(rec_of(ep, runs[i], setting=2))
        if todo:
            base_eps = [r for r in ledger.records if r["policy_seed"] == seed and r["row"] == "baseline"]
            log(f"   baseline success {100 * np.mean([r['success'] for r in base_eps]):.0f} %")
        for (setting, feature, row, direction), path in arts.items():
            rr = [r for r in runs if setting == 2 or r[2] == "place"]
            spec = ROW[row]
            kw = {"setting": setting, "feature": feature, "direction": direction, "row": row}
            todo = ledger.todo(keys(rr, **kw))
            if not todo:
                continue
            sub = [rr[i] for i in todo]

            is_vlm = isinstance(path, list)
            name = vlm_group_name(path) if is_vlm else path.name

            def record(i, ep, pert, agree, layer, sub=sub, spec=spec, kw=kw, name=name):
                ledger.add(
                    rec_of(ep, sub[i], kind=spec.kind, alpha=spec.alpha, layer=layer, pert=pert, **kw),
                    artifact=name,
                    agreement=agree,
                )

            (steered_vlm_condition if is_vlm else steered_condition)(
                policy,
                pre,
                post,
                sub,
                path,
                spec.alpha,
                f"s{seed} {feature} {row} {direction} (setting {setting})",
                on_episode=record,
            )
        if prompts:
            for (feature, direction), suffix in PROMPTS.items():
                kw = {"setting": 2, "feature": feature, "direction": direction, "row": f"prompt:{suffix.strip()}"}
                for i in ledger.todo(keys(runs, **kw)):
                    (ep,) = run_condition(
                        policy,
                        [runs[i][:2]],
                        task_suffix=suffix,
                        preprocessor=pre,
                        postprocessor=post,
                        progress=False,
                    )
                    ledger.add(rec_of(ep, runs[i], kind="prompt", **kw))
    finally:
        for env, *_ in runs:
            env.close()
        sres["agreement"] = {n: ledger.agreement_of(n) for n in agreement_names}
    agreement = sres["agreement"]
    n_calls = sum(x["calls"] for x in agreement.values())
    log(
        f"   native vs reference: {n_calls} calls, max |diff| "
        f"{max((x['max_abs_diff'] for x in agreement.values()), default=0):.1e}, all agree: "
        f"{all(x['agree'] for x in agreement.values())}"
    )
    return ledger.records[first:]


def vlm_group_name(paths: list[Path]) -> str:
    """The name a VLM row's per-layer artifacts go by in ``agreement.jsonl`` and ``results.json``:
    ``speed-vlm-mean-difference-decrease.vlm0-3`` for layers 0..3."""
    stem = paths[0].name.split(".vlm")[0]
    return f"{stem}.vlm0-{len(paths) - 1}"


RUN_CONFIG_KEYS = ("seeds", "n_fit", "n_eval", "rows", "settings", "prompts", "max_tail", "dimas_solver", "quick")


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
    resume: bool = False,
    max_episodes: int | None = None,
) -> dict:
    """Every stage for every seed; writes ``episodes.csv``, ``table.*``, ``results.json`` and ``report.md``.

    ``resume``: go on with the run in ``out`` (same configuration, checked against its
    ``run-config.json``): every (seed, setting, condition, episode) already in ``episodes.csv`` is
    skipped, as are the fitting rollouts and artifact groups an earlier session finished.
    ``max_episodes``: end this session after that many new held-out episodes (``res["complete"]``
    is then false and no table is written); the next ``resume`` goes on from there."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import datasets
    import torch

    # LeRobot's dataset writer shows a "Map" bar per recorded episode; the run has its own bars
    datasets.disable_progress_bars()

    torch.set_num_threads(1)
    from .report import write_report

    t0 = time.time()
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    rows = [r.name for r in ROWS] if rows is None else list(rows)
    config = {
        "seeds": list(seeds),
        "n_fit": n_fit,
        "n_eval": n_eval,
        "rows": rows,
        "settings": list(settings),
        "prompts": prompts,
        "max_tail": max_tail,
        "dimas_solver": dimas_solver,
        "quick": quick,
    }
    cfg_path = out / "run-config.json"
    if resume and cfg_path.exists():
        old = json.loads(cfg_path.read_text())
        diff = {k: (old.get(k), config[k]) for k in RUN_CONFIG_KEYS if old.get(k) != config[k]}
        if set(diff) == {"rows"} and set(old.get("rows") or ()) < set(config["rows"]):
            # rows added to a run in progress (e.g. the VLM baseline): every unit of the old rows
            # is still in its ledger and every artifact is reused; only the new rows run
            added = [r for r in config["rows"] if r not in old["rows"]]
            log(f"--resume: adding the rows {added} to the run in {out}")
            cfg_path.write_text(json.dumps(config, indent=2))
            diff = {}
        if diff:
            raise SystemExit(f"--resume: {out} was started with another configuration (was, now): {diff}")
        log(f"resuming the run in {out}")
    else:
        _fresh_out(out)
        cfg_path.write_text(json.dumps(config, indent=2))
    sessions_path = out / "sessions.json"
    sessions = json.loads(sessions_path.read_text()) if resume and sessions_path.exists() else []
    cli = steermap_cli()
    if cli is None:
        raise SystemExit(
            "steermap CLI not found: build it (scripts/setup.sh or cargo build --release) or set STEERMAP_CLI"
        )
    res: dict = {
        "started": sessions[0]["started"] if sessions else started,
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
    ledger = Ledger(out, resume=resume, max_episodes=max_episodes)
    if ledger.resumed:
        log(f"   {ledger.resumed} episodes recorded by earlier sessions are skipped")
    # recorded now, completed at the end: a killed session stays in the record (seconds unknown)
    sessions.append({"started": started, "seconds": None, "new_episodes": None, "complete": False})
    sessions_path.write_text(json.dumps(sessions, indent=2))
    complete = True
    try:
        for seed in seeds:
            run_seed(
                seed, out, cli, n_fit, n_eval, rows, settings, prompts, res, checkpoints, max_tail, dimas_solver, ledger
            )
    except Stopped as e:
        complete = False
        log(f"stopped: {e}; go on with --resume")
    sessions[-1] = {
        "started": started,
        "seconds": round(time.time() - t0),
        "new_episodes": ledger.new,
        "complete": complete,
    }
    sessions_path.write_text(json.dumps(sessions, indent=2))
    res["sessions"] = sessions
    res["complete"] = complete
    res["wall_s"] = sum(s["seconds"] or 0 for s in sessions)
    if not complete:
        return res
    # the table is computed from the CSV as written, so stats.py reproduces it exactly
    back = read_csv(out / "episodes.csv")
    res["episodes"] = len(back)
    tab, base, cons = table(back), baseline_summary(back), contrasts(back)
    (out / "table.json").write_text(json.dumps({"baseline": base, "rows": tab, "contrasts": cons}, indent=2))
    (out / "table.md").write_text(markdown(tab, base, cons))
    res["baseline"] = base
    res["table"] = tab
    res["contrasts"] = cons
    (out / "results.json").write_text(json.dumps(res, indent=2, default=str))
    write_report(res, out)
    log(f"done in {time.time() - t0:.0f} s ({len(sessions)} session(s), {res['wall_s']} s): {out / 'report.md'}")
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
    p.add_argument(
        "--resume",
        action="store_true",
        help="go on with the run in --out (same options): skip every episode already in its episodes.csv",
    )
    p.add_argument(
        "--max-episodes",
        type=int,
        default=None,
        help="end this session after this many new held-out episodes (then --resume goes on)",
    )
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
        resume=a.resume,
        max_episodes=a.max_episodes,
    )
    if not res["complete"]:
        return 0
    ok = all(
        all(v["ok"] for v in s["validate_native"].values())
        and all(v["ok"] for v in s["validate_wasm"].values())
        and all(x["agree"] for x in s["agreement"].values())
        for s in res["seeds"].values()
    )
    return 0 if ok else 1


__all__ = ["DIRECTIONS", "FULL", "QUICK", "main", "run"]
