"""``python -m steermap_export.paper_demo``: the paper's speed and height steering, end to end, offline.

Stages (each prints progress; outputs under ``--out``, default ``out/paper-demo``):

1. load the shipped policy (``checkpoint/``, trained by :mod:`.train`; nothing is retrained);
2. record baseline rollouts on the training init states with the expert's layer -2 captured
   (a LeRobotDataset, ``rollouts/``);
3. fit speed and z-displacement artifacts, both directions, with DiMaS (exact OT, ``emd``; the
   paper uses ``pot-lowrank``), mean-difference and ridge regression (``artifacts/``);
4. validate every artifact with the Rust CLI (``steermap validate --deep``) and the wasm build in
   Node (``tests/wasm/validate-files.mjs``);
5. steered rollouts on the held-out init states at alpha = 0.5 for every artifact, with the Python
   reference as the in-policy backend; every call is logged;
6. the alpha sweep (0, 0.3, 0.5, 0.7, 1.0) for the DiMaS artifacts;
7. native vs reference: every logged steered call is re-run through ``steermap apply`` and compared;
8. the report: ``report.md``, ``results.json``, box plots per feature, ``alpha-sweep.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from .envs import HELD_OUT, N_TRAIN_INIT, TASKS, DemoEnv, seed_of

FEATURES = ("speed", "z-displacement")
DIRECTIONS = ("decrease", "increase")
METHODS = ("dimas", "mean-difference", "regression")
SWEEP = (0.0, 0.3, 0.5, 0.7, 1.0)
LAYER = -2
REPO = Path(__file__).resolve().parents[3]


def log(msg: str) -> None:
    print(f"[paper-demo {time.strftime('%H:%M:%S')}] {msg}", flush=True)


class LoggingBackend:
    """Wraps a steering backend and keeps (step, input block, output block, steered) per call."""

    def __init__(self, inner):
        self.inner = inner
        self.manifest = inner.manifest
        self.calls: list[tuple[int, np.ndarray, np.ndarray, list[int], float]] = []

    def apply(self, step, block, n_tokens, alpha):
        x = np.array(block, dtype=np.float32, copy=True)
        out, steered = self.inner.apply(step, block, n_tokens, alpha)
        self.calls.append((int(step), x, np.asarray(out, dtype=np.float32).reshape(x.shape).copy(),
                           [int(p) for p in steered], float(alpha)))
        return out, steered


def find_cli() -> Path | None:
    for p in (os.environ.get("STEERMAP_CLI"), REPO / "target" / "release" / "steermap"):
        if p and Path(p).exists():
            return Path(p)
    return shutil.which("steermap") and Path(shutil.which("steermap"))


def artifact_name(feature: str, method: str, direction: str) -> str:
    return f"{feature}-{method}-{direction}.steer.safetensors"


# ---------------------------------------------------------------------------- stages


def record_baseline(policy, pre, post, root: Path, n_per_task: int):
    from ..lerobot.record import record

    runs = [(DemoEnv(t), seed_of(t, i)) for t in TASKS for i in range(n_per_task)]
    if root.exists():
        shutil.rmtree(root)
    _, eps = record(policy, runs, root, layers=[LAYER], preprocessor=pre, postprocessor=post,
                    policy_id="steermap/paper-demo-tiny-smolvla", progress=True)
    for env, _ in runs:
        env.close()
    return eps


def fit_all(rollouts: Path, art_dir: Path, seed: int = 0, success_only: bool = True) -> dict:
    from ..fit import fit_artifact, write_artifact
    from ..lerobot.dataset_io import load_step_data

    data = load_step_data(rollouts, layer=LAYER)
    art_dir.mkdir(parents=True, exist_ok=True)
    out = {}
    for feature in FEATURES:
        for method in METHODS:
            for direction in DIRECTIONS:
                t = time.time()
                kw = dict(feature=feature, direction=direction, method=method, seed=seed, success_only=success_only)
                if method == "dimas":
                    kw.update(solver="emd", store_plan=True, max_tail_samples=600)
                art = fit_artifact(data, **kw)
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
    script = REPO / "tests" / "wasm" / "validate-files.mjs"
    node = shutil.which("node")
    if node is None or not (REPO / "wasm" / "pkg" / "node" / "steermap_wasm.js").exists():
        return {p.name: {"ok": False, "output": "node or wasm/pkg/node missing (scripts/build-wasm.sh)"} for p in paths}
    r = subprocess.run([node, str(script), *map(str, paths)], capture_output=True, text=True, cwd=REPO)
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
    from ..lerobot.evaluate import run_condition
    from ..lerobot.steering import load_steering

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
        r = subprocess.run([str(cli), "apply", str(path), "--input", str(inp), "--output", str(outp),
                            "--step", str(m), "--alpha", repr(alpha)], capture_output=True, text=True)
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
    return {"calls": n_calls, "calls_with_steering": n_steered, "max_abs_diff": max_diff,
            "max_rel_diff": max_rel, "steered_set_mismatches": mismatched_sets, "alpha": alpha,
            "agree": mismatched_sets == 0 and max_rel <= 1e-6}


# ---------------------------------------------------------------------------- report


def _fmt_p(p):
    if p is None:
        return "n/a"
    return "<1e-4" if p < 1e-4 else f"{p:.4f}"


def sweep_plot(sweep: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(FEATURES), figsize=(5.2 * len(FEATURES), 4.0), dpi=100)
    for ax, feature in zip(np.atleast_1d(axes), FEATURES):
        for direction, color in zip(DIRECTIONS, ("#1f77b4", "#d62728")):
            pts = sweep.get(f"{feature}|{direction}", [])
            if not pts:
                continue
            x = [p["delta_pct"] for p in pts]
            y = [100 * p["success_rate"] for p in pts]
            ax.plot(x, y, "-o", color=color, label=f"DiMaS {direction}")
            for p, xi, yi in zip(pts, x, y):
                sig = p["p_value"] is not None and p["p_value"] < 0.01
                ax.annotate(f"α={p['alpha']:g}{'*' if sig else ''}", (xi, yi), textcoords="offset points",
                            xytext=(4, 4), fontsize=8)
        ax.axvline(0, color="#999", lw=0.8)
        ax.set_xlabel(f"{feature}: change vs baseline (%)")
        ax.set_ylabel("success rate (%)")
        ax.set_title(f"{feature}: trade-off over α (* p < 0.01)")
        ax.set_ylim(-5, 105)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def write_report(out: Path, res: dict) -> Path:
    L = []
    L.append("# steermap paper demo: speed and height steering of a tiny SmolVLA\n")
    L.append(f"Run {res['started']} on {res['machine']}, wall time {res['wall_s']:.0f} s"
             f"{' (--quick)' if res['quick'] else ''}. Policy: `{res['checkpoint']}` "
             f"(held-out success when trained: {res.get('trained_success')}). Tasks {', '.join(TASKS)}; "
             f"fit on {res['n_fit_episodes']} baseline rollouts from training init states "
             f"({'successful episodes only' if res['fit_success_only'] else 'all episodes: too few succeeded'}); evaluated on "
             f"{res['n_eval_episodes']} held-out init states (paired: same state and noise seed per condition). "
             "Steering at layer -2 of the action expert, every flow-matching step, the executed tokens; "
             "in-policy backend: the Python reference.\n")
    L.append("Per-episode features (the paper's): speed = mean over frames of |a_xyz|; z-displacement = "
             "sum over frames of |dz|. p: paired t-test vs baseline. DiMaS uses exact OT (`emd`); the "
             "paper uses `pot-lowrank`. α = 0.5 for every method here (the paper's appendix uses α = 1 for "
             "the linear baselines).\n")
    b = res["baseline"]
    L.append(f"Baseline: success {100 * b['success_rate']:.0f} %, speed {b['speed']:.3f}, "
             f"z-displacement {b['z-displacement']:.3f}.\n")
    L.append("| feature | method | direction | α | SR base | SR steered | feature base | steered | change | p | "
             "gate fired | frames/episode base → steered | intended direction, p < 0.01 |")
    L.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in res["rows"]:
        ok = "yes" if r["intended_significant"] else "no"
        L.append(
            f"| {r['feature']} | {r['method']} | {r['direction']} | {r['alpha']:g} | "
            f"{100 * r['sr_base']:.0f} % | {100 * r['success_rate']:.0f} % | {r['base_mean']:.3f} | "
            f"{r['mean']:.3f} | {r['delta_pct']:+.1f} % | {_fmt_p(r['p_value'])} | "
            f"{'n/a' if r['gate_fire_rate'] is None else f'{100 * r['gate_fire_rate']:.0f} %'} | "
            f"{r['frames_base']:.0f} → {r['frames']:.0f} | {ok} |"
        )
    L.append("")
    L.append("## Verdict (what this run measured)\n")
    for r in res["rows"]:
        if r["method"] != "dimas":
            continue
        moved = "shifted" if r["intended_significant"] else "did not significantly shift"
        L.append(f"- DiMaS {r['feature']} {r['direction']}: {moved} the feature in the intended direction "
                 f"({r['delta_pct']:+.1f} %, p = {_fmt_p(r['p_value'])}); success rate "
                 f"{100 * r['sr_base']:.0f} % → {100 * r['success_rate']:.0f} % "
                 f"({100 * (r['success_rate'] - r['sr_base']):+.0f} points); episodes {r['frames_base']:.0f} → "
                 f"{r['frames']:.0f} frames on average.")
    L.append("\nBoth features are the paper's per-episode definitions: z-displacement accumulates |dz| over the "
             "episode, so a steered policy that fails or dawdles (longer episodes) accumulates more of it; read "
             "it together with the success rate and the episode length.\n")
    L.append("## Alpha sweep (DiMaS)\n")
    L.append("| feature | direction | α | SR | feature mean | change | p | frames/episode |")
    L.append("|---|---|---|---|---|---|---|---|")
    for key, pts in res["sweep"].items():
        f, d = key.split("|")
        for p in pts:
            L.append(f"| {f} | {d} | {p['alpha']:g} | {100 * p['success_rate']:.0f} % | {p['mean']:.3f} | "
                     f"{p['delta_pct']:+.1f} % | {_fmt_p(p['p_value'])} | {p['frames']:.0f} |")
    L.append("\nα = 0 is the baseline run itself (at α = 0 the hooks leave the residual bit-identical).\n")
    L.append("![alpha sweep](alpha-sweep.png)\n")
    for f in FEATURES:
        L.append(f"![{f}]({f}.png)\n")
    L.append("## Checks\n")
    nv = all(v["ok"] for v in res["validate_native"].values())
    wv = all(v["ok"] for v in res["validate_wasm"].values())
    L.append(f"- `steermap validate --deep`: {sum(v['ok'] for v in res['validate_native'].values())}/"
             f"{len(res['validate_native'])} valid{'' if nv else ' (FAILURES: see results.json)'}.")
    L.append(f"- wasm (Node) load + deep validate + prepare: {sum(v['ok'] for v in res['validate_wasm'].values())}/"
             f"{len(res['validate_wasm'])}{'' if wv else ' (FAILURES: see results.json)'}.")
    ag = res["agreement"]
    tot = sum(a["calls"] for a in ag.values())
    mx = max((a["max_abs_diff"] for a in ag.values()), default=0.0)
    mism = sum(a["steered_set_mismatches"] for a in ag.values())
    L.append(f"- native (`steermap apply`) vs Python reference on every steered call of every steered run: "
             f"{tot} calls ({sum(a['calls_with_steering'] for a in ag.values())} with the gate firing), "
             f"max |diff| = {mx:.1e} (max |diff| / max(1, |value|) = "
             f"{max((a['max_rel_diff'] for a in ag.values()), default=0.0):.1e}; the blend's f32 rounding), "
             f"steered-token sets differing: {mism}.")
    L.append("")
    L.append("## How this differs from the paper\n")
    L.append("- Policy: a ~1.2 M-parameter SmolVLA (random-init tiny SmolVLM backbone, expert width 96, "
             "chunk 10, 5 executed actions) trained from scratch for minutes on CPU, not SmolVLA/pi0.5 "
             "fine-tuned on LIBERO.\n- Task: this repository's MuJoCo tabletop (mocap gripper, one cube), "
             "not LIBERO; the state includes the cube and pad positions (privileged state).\n"
             "- Data: tens of rollouts, not thousands; OT with `emd` on a few hundred samples per tail, not "
             "low-rank OT on the paper's sets; α = 0.5 for all methods.")
    p = out / "report.md"
    p.write_text("\n".join(L) + "\n")
    return p


# ---------------------------------------------------------------------------- main


def run(out: Path, quick: bool = False, n_fit: int | None = None, n_eval: int | None = None,
        checkpoint: Path | None = None, sweep_alphas=SWEEP) -> dict:
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(1)
    from ..lerobot.evaluate import episode_values, paired_p, run_condition
    from .policy import CHECKPOINT, load_policy

    t0 = time.time()
    n_fit = n_fit or (3 if quick else N_TRAIN_INIT)
    n_eval = n_eval or (2 if quick else len(HELD_OUT))
    checkpoint = Path(checkpoint or CHECKPOINT)
    if out.exists() and any(out.iterdir()):
        if not ((out / "results.json").exists() or (out / "rollouts").exists()):
            raise SystemExit(f"{out} exists and is not a previous paper-demo output; choose another --out")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    cli = find_cli()
    if cli is None:
        raise SystemExit("steermap CLI not found: build it (scripts/setup.sh or cargo build --release) or set STEERMAP_CLI")
    res: dict = {"started": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "quick": quick,
                 "machine": f"{os.cpu_count()} CPU cores, torch threads 1", "checkpoint": str(checkpoint.name)}
    tj = checkpoint / "training.json"
    if tj.exists():
        res["trained_success"] = json.loads(tj.read_text()).get("held_out_success")

    log("1/8 loading the shipped policy")
    policy, pre, post = load_policy(checkpoint)

    log(f"2/8 recording baseline rollouts for fitting ({n_fit} per task, training init states 0..{n_fit - 1})")
    fit_eps = record_baseline(policy, pre, post, out / "rollouts", n_fit)
    res["n_fit_episodes"] = len(fit_eps)
    res["fit_success_rate"] = float(np.mean([e.success for e in fit_eps]))
    log(f"   {len(fit_eps)} episodes, success {100 * res['fit_success_rate']:.0f} %")

    log("3/8 fitting speed and z-displacement artifacts (DiMaS emd, mean-difference, regression; both directions)")
    # the paper fits on successful rollouts; with too few of them (a weak policy, --quick) use all
    res["fit_success_only"] = res["fit_success_rate"] >= 0.3
    arts = fit_all(out / "rollouts", out / "artifacts", success_only=res["fit_success_only"])
    paths = list(arts.values())

    log("4/8 validating with the Rust CLI (--deep) and the wasm build (Node)")
    res["validate_native"] = validate_native(cli, paths)
    res["validate_wasm"] = validate_wasm(paths)
    log(f"   native {sum(v['ok'] for v in res['validate_native'].values())}/{len(paths)}, "
        f"wasm {sum(v['ok'] for v in res['validate_wasm'].values())}/{len(paths)}")

    log(f"5/8 baseline and steered rollouts at alpha 0.5 on held-out init states ({n_eval} per task)")
    runs = held_out_runs(n_eval)
    res["n_eval_episodes"] = len(runs)
    base = run_condition(policy, runs, preprocessor=pre, postprocessor=post, desc="baseline")
    base_sr = float(np.mean([e.success for e in base]))
    base_v = {f: episode_values(base, f) for f in FEATURES}
    res["baseline"] = {"success_rate": base_sr, **{f: float(base_v[f].mean()) for f in FEATURES}}
    conditions = {f: {"baseline": base} for f in FEATURES}
    agreement, rows, logs = {}, [], {}

    def summarize(feature, direction, method, alpha, eps, layer):
        v = episode_values(eps, feature)
        rates = [e.gate_rate(layer) for e in eps]
        rates = [r for r in rates if not np.isnan(r)]
        p = paired_p(base_v[feature], v)
        bm = float(base_v[feature].mean())
        delta = float(v.mean() - bm)
        sign = -1 if direction == "decrease" else 1
        return {
            "feature": feature, "method": method, "direction": direction, "alpha": alpha,
            "success_rate": float(np.mean([e.success for e in eps])), "sr_base": base_sr,
            "base_mean": bm, "mean": float(v.mean()), "delta": delta,
            "delta_pct": 100 * delta / bm if bm else float("nan"), "p_value": p,
            "gate_fire_rate": float(np.mean(rates)) if rates else None,
            "frames_base": float(np.mean([len(e.frames) for e in base])),
            "frames": float(np.mean([len(e.frames) for e in eps])),
            "intended_significant": bool(p is not None and p < 0.01 and sign * delta > 0),
        }

    for (feature, method, direction), path in arts.items():
        name = f"{method} {direction}"
        eps, calls, layer = steered_condition(policy, pre, post, runs, path, 0.5, f"{feature} {name} a=0.5")
        conditions[feature][name] = eps
        logs[(feature, method, direction, 0.5)] = (path, calls)
        r = summarize(feature, direction, method, 0.5, eps, layer)
        rows.append(r)
        log(f"   {feature} {name}: SR {100 * r['success_rate']:.0f} %, change {r['delta_pct']:+.1f} %, "
            f"p {_fmt_p(r['p_value'])}")
    res["rows"] = rows

    log(f"6/8 alpha sweep {list(sweep_alphas)} (DiMaS)")
    sweep = {}
    for feature in FEATURES:
        for direction in DIRECTIONS:
            pts = []
            path = arts[(feature, "dimas", direction)]
            for a in sweep_alphas:
                if a == 0.0:
                    r = summarize(feature, direction, "dimas", 0.0, base, layer=-1)
                elif a == 0.5:
                    r = next(x for x in rows if (x["feature"], x["method"], x["direction"]) == (feature, "dimas", direction))
                else:
                    eps, calls, layer = steered_condition(policy, pre, post, runs, path, a,
                                                          f"{feature} dimas {direction} a={a:g}")
                    logs[(feature, "dimas", direction, a)] = (path, calls)
                    r = summarize(feature, direction, "dimas", a, eps, layer)
                pts.append({k: r[k] for k in ("alpha", "success_rate", "mean", "delta_pct", "p_value", "frames")})
            sweep[f"{feature}|{direction}"] = pts
    res["sweep"] = sweep
    for env, _ in runs:
        env.close()

    log(f"7/8 native vs reference on every steered call ({len(logs)} steered runs)")
    for (feature, method, direction, a), (path, calls) in logs.items():
        agreement[f"{path.name}@{a:g}"] = native_agreement(cli, path, calls, out / "agreement-tmp")
    shutil.rmtree(out / "agreement-tmp", ignore_errors=True)
    res["agreement"] = agreement
    log(f"   {sum(x['calls'] for x in agreement.values())} calls, max |diff| "
        f"{max(x['max_abs_diff'] for x in agreement.values()):.1e}, all agree: "
        f"{all(x['agree'] for x in agreement.values())}")

    log("8/8 writing the report")
    from ..lerobot.evaluate import plot, summarize as ev_summarize

    for f in FEATURES:
        st = ev_summarize(conditions[f], f)
        plot(conditions[f], st, f, out / f"{f}.png", title=f"{f}: per-episode, held-out init states (α = 0.5)")
    sweep_plot(sweep, out / "alpha-sweep.png")
    res["wall_s"] = time.time() - t0
    (out / "results.json").write_text(json.dumps(res, indent=2, default=str))
    rep = write_report(out, res)
    log(f"done in {res['wall_s']:.0f} s: {rep}")
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="out/paper-demo")
    p.add_argument("--quick", action="store_true", help="few episodes (the CI test)")
    p.add_argument("--fit-episodes", type=int, default=None, help="baseline rollouts per task for fitting")
    p.add_argument("--eval-episodes", type=int, default=None, help="held-out init states per task (<= 10)")
    p.add_argument("--checkpoint", default=None)
    a = p.parse_args(argv)
    res = run(Path(a.out), quick=a.quick, n_fit=a.fit_episodes, n_eval=a.eval_episodes,
              checkpoint=Path(a.checkpoint) if a.checkpoint else None,
              sweep_alphas=(0.0, 0.5, 1.0) if a.quick else SWEEP)
    ok = (all(v["ok"] for v in res["validate_native"].values()) and all(v["ok"] for v in res["validate_wasm"].values())
          and all(x["agree"] for x in res["agreement"].values()))
    return 0 if ok else 1
