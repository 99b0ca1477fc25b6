"""The paper demo's ``report.md`` and one plot (change per row, every seed), from the results.

Every number comes from ``results.json`` / ``table.json``, which :mod:`.stats` recomputes from
``episodes.csv``.
"""

from __future__ import annotations

from pathlib import Path

from .conditions import DIMAS_SOLVER, EXACT_SOLVER, ROW, ROWS
from .stats import markdown

__all__ = ["DIFFERENCES", "plot_changes", "write_report"]

#: every difference from the paper, one line each (aspect, paper, this demo)
DIFFERENCES = (
    (
        "model",
        "SmolVLA (450 M, pretrained SmolVLM) and pi0.5 (3 B), LIBERO-finetuned",
        "a 1.2 M-parameter SmolVLA: random, frozen vision encoder and random text model (never pretrained), "
        "trained on scripted demos; privileged object positions in the state, so the vision-language part is "
        "vestigial (measured: one fixed image in place of the camera leaves success unchanged, "
        "`results/image-only.md`) and the paper's arguments about pretrained representations are not tested",
    ),
    (
        "data",
        "LIBERO demonstrations (human teleoperation)",
        "scripted expert with per-episode horizontal speed, vertical speed and lift/carrying height "
        "(tail_check.md: the tails see those within the same phases)",
    ),
    (
        "tasks",
        "LIBERO suites (10 tasks each, 50 init states)",
        "2 MuJoCo tabletop tasks (lift with a 10-step hold, place); 40 training and 25 held-out init states each",
    ),
    (
        "solver",
        "POT low-rank Sinkhorn, reg 1e-4, rank min(n, m)",
        f"primary row: {DIMAS_SOLVER} at those parameters on <= 600 samples per tail; "
        f"second row: exact OT ({EXACT_SOLVER})",
    ),
    (
        "placement",
        "DiMaS in the action expert; mean-difference in the VLM at every layer (token-averaged); regression in both",
        "DiMaS, its controls and nulls, FM mean-difference and FM regression in the action expert at layer -2 "
        "(of 4), tokens 0..4 (the executed actions); `vlm-mean-difference` where the paper puts it: every VLM "
        "layer (all 4 of the truncated tiny VLM; a shift at the last one cannot reach the actions), "
        "token-averaged over every prefix position, gated per layer, full shift, once per chunk in the prefix "
        "pass (its mean ||dh|| is in the VLM's 128-d space, the FM rows' in the expert's 96-d space); "
        "`vlm-regression` likewise (the ridge probe on each layer's token mean, one shift for every token)",
    ),
    ("alpha", "0.5 for DiMaS; baselines at full strength", "the same (0.5; 1.0)"),
    ("chunk", "50 actions (SmolVLA, 1 executed) / 10 (pi0.5)", "10 actions, 5 executed, 10 flow steps"),
    (
        "controls",
        "none",
        "target-mean blend (control), DiMaS on shuffled labels and a random direction of "
        "mean-difference's norm (nulls; in the VLM too, per layer), mean ||dh|| per row",
    ),
    (
        "statistics",
        "paired t-test per condition; no multiple-testing correction is described",
        "paired t-test over (seed, task, init state) pairs, Holm over every test of the table; a second "
        "family (its own Holm) pairs each method with its null, DiMaS with the target-mean control, and each "
        "row's decrease with its increase",
    ),
    (
        "settings",
        "4 generalisation settings",
        "Setting 2 (held-out init states, both tasks) and Setting 3 "
        "(fit on lift, evaluate on place); Settings 1 and 4 not run",
    ),
    (
        "prompts",
        '"Do this quickly." / "Do this slowly." / "Do this at high height." / "Do this at low height."',
        '" Move faster." / " Move slower." / " Lift higher." / " Lift lower." are run, but the tiny word-level '
        "tokenizer knows only the training "
        "instructions' words: every suffix tokenizes to `<unk> <unk> .`, so the four prompt rows are one "
        "perturbation (two unknown tokens), not instructions the policy can follow",
    ),
    (
        "policy seeds",
        "one released checkpoint per model",
        "3 policies trained from scratch with one recipe (`checkpoints/seed{0,1,2}`, `train --seed N` "
        "regenerates them); every table row pools their pairs and lists the change per seed",
    ),
)


def plot_changes(tab: list[dict], path: Path) -> Path | None:
    """Change (%) of the paper's metric per row, one panel per (feature, direction), Setting 2."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [(f, d) for f in ("speed", "z-displacement") for d in ("decrease", "increase")]
    fig, axes = plt.subplots(1, 4, figsize=(17, 4.2), dpi=100, sharey=False)
    metric = {"speed": "speed", "z-displacement": "z_sum"}
    for ax, (f, d) in zip(axes, panels, strict=True):
        rows = [
            r
            for r in tab
            if r["setting"] == 2 and r["feature"] == f and r["direction"] == d and r["metric"] == metric[f]
        ]
        names = [r["row"] for r in rows]
        for i, r in enumerate(rows):
            color = {
                "paper": "#1f77b4",
                "variant": "#6baed6",
                "control": "#ff7f0e",
                "null": "#999999",
                "baseline": "#2ca02c",
                "prompt": "#9467bd",
            }.get(r["kind"], "k")
            ax.bar(i, r["delta_pct"], color=color, alpha=0.9 if r["intended_and_significant"] else 0.4)
            for v in r["delta_pct_per_seed"].values():
                ax.plot(i, v, "k.", ms=4)
        ax.axhline(0, color="k", lw=0.8)
        ax.set_xticks(range(len(names)), names, rotation=55, ha="right", fontsize=8)
        ax.set_title(f"{f} {d}", fontsize=10)
        ax.set_ylabel("change vs baseline (%)")
    fig.suptitle("Setting 2; opaque = intended direction, Holm p < 0.05; dots = policy seeds", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path


def _wall(res: dict) -> str:
    """The run's time as far as its sessions recorded it (a killed session has no duration; runs
    from before sessions were recorded at their start have none for their early sessions)."""
    sessions = res.get("sessions") or []
    text = f"{res['wall_s'] / 60:.1f} min over {len(sessions)} recorded session(s)"
    unknown = sum(s.get("seconds") is None for s in sessions)
    if unknown:
        text += f", {unknown} of them killed before recording their time"
    recorded = sum(s.get("new_episodes") or 0 for s in sessions)
    total = res.get("episodes")
    if total and recorded < total:
        text += f"; {recorded} of the {total} episodes ran in recorded sessions (earlier ones were not recorded)"
    return text


def _verdicts(tab: list[dict], solver: str = DIMAS_SOLVER, cons: list[dict] = ()) -> list[str]:
    out = []
    for r in tab:
        if r["kind"] == "paper" and r["metric"] in ("speed", "z_sum"):
            ok = (
                "moves it as intended"
                if r["intended_and_significant"]
                else "does not move it significantly as intended"
            )
            out.append(
                f"- Setting {r['setting']}, {r['feature']} {r['direction']}: DiMaS ({solver}) {ok} "
                f"({r['delta_pct']:+.1f} %, Holm p {r['p_holm']:.3g}, SR {100 * r['success_rate']:.0f} %)."
            )
    nulls = [r for r in tab if r["kind"] == "null" and r["intended_and_significant"]]
    out.append(
        f"- Nulls that moved the feature in the intended direction after Holm: {len(nulls)}"
        + (
            ": " + ", ".join(f"{r['feature']} {r['direction']} {r['row']} ({r['metric']})" for r in nulls)
            if nulls
            else ""
        )
        + "."
    )
    for r in cons:
        if r["row"] == "dimas" and r["other_kind"] in ("null", "direction") and r["metric"] in ("speed", "z_sum"):
            what = (
                f"further than its null `{r['other']}`"
                if r["other_kind"] == "null"
                else "lower when asked to decrease than when asked to increase"
            )
            where = f"Setting {r['setting']}, {r['feature']}" + (
                f" {r['direction']}" if r["other_kind"] == "null" else ""
            )
            verdict = "moves it " + what if r["as_intended"] else "does not move it significantly " + what
            out.append(
                f"- {where}: DiMaS {verdict} ({r['delta_pct']:+.1f} % of the baseline, Holm p {r['p_holm']:.3g} "
                "in the contrast family)."
            )
    return out


def write_report(res: dict, out: Path) -> Path:
    tab = res["table"]
    png = plot_changes(tab, out / "changes.png")
    seeds = res["seeds"]
    n_art = sum(len(s["validate_native"]) for s in seeds.values())
    ok_n = sum(sum(v["ok"] for v in s["validate_native"].values()) for s in seeds.values())
    ok_w = sum(sum(v["ok"] for v in s["validate_wasm"].values()) for s in seeds.values())
    ag = [x for s in seeds.values() for x in s["agreement"].values()]
    lines = [
        "# Paper demo: DiMaS speed and height steering in a toy setting",
        "",
        f"Run started {res['started']} on {res['machine']}; {_wall(res)}; "
        f"{'QUICK run (one seed, few episodes): not evidence' if res['quick'] else 'run'}. Policy seeds "
        f"{res['policy_seeds']}, {res['n_fit_per_task']} fitting rollouts and {res['n_eval_per_task']} "
        "held-out episodes per task and condition.",
        "",
        "Settings: " + "; ".join(res["settings"].values()) + ".",
        "",
        (
            f"**The primary DiMaS row ran with `{res['dimas_solver']}` in this run, not the configured "
            f"`{DIMAS_SOLVER}`** (overridden with `--dimas-solver`): the rows' labels below name the configured one."
            if res.get("dimas_solver", DIMAS_SOLVER) != DIMAS_SOLVER
            else ""
        ),
        "",
        "Rows: "
        + "; ".join(f"`{r.name}` = {r.label} (alpha {r.alpha:g})" for r in ROWS if r.name in res.get("rows", ROW))
        + ".",
        "",
        "## What the numbers say",
        "",
        *_verdicts(tab, res.get("dimas_solver", DIMAS_SOLVER), res.get("contrasts") or []),
        "",
        "## Table (recomputed by `python examples/paper_demo/stats.py episodes.csv`)",
        "",
        markdown(tab, res["baseline"], res.get("contrasts")),
        f"![changes]({png.name})" if png else "",
        "",
        "## Checks",
        "",
        f"- {ok_n}/{n_art} artifacts pass `steermap validate --deep` (Rust CLI), {ok_w}/{n_art} load, "
        "deep-validate and prepare in the wasm build (Node).",
        f"- Native runtime in the loop: {sum(x['calls'] for x in ag)} steered calls, each also run through the "
        f"Python reference: max |diff| {max((x['max_abs_diff'] for x in ag), default=0):.1e}, "
        f"{sum(x['steered_set_mismatches'] for x in ag)} calls with a different steered set; all agree: "
        f"{all(x['agree'] for x in ag)}.",
        "",
        "## Policy seeds",
        "",
    ]
    for s, d in seeds.items():
        tr = d.get("training") or {}
        lines.append(
            f"- seed {s}: held-out success at training {tr.get('held_out_success')}, steps {tr.get('steps')}, "
            f"init {tr.get('init') or 'from scratch'}; fitting rollouts succeed {100 * d['fit_success_rate']:.0f} %, "
            f"fits took {d['fit_seconds']:.0f} s."
        )
    lines += ["", "## Differences from the paper", "", "| aspect | paper | this demo |", "|---|---|---|"]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in DIFFERENCES]
    lines.append("")
    path = out / "report.md"
    path.write_text("\n".join(x for x in lines if x is not None))
    return path


def main(argv=None) -> int:
    """``python -m paper_demo.report OUT``: rewrite OUT/report.md and OUT/changes.png from OUT/results.json."""
    import argparse
    import json

    p = argparse.ArgumentParser(description=main.__doc__)
    p.add_argument("out")
    a = p.parse_args(argv)
    out = Path(a.out)
    print(write_report(json.loads((out / "results.json").read_text()), out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
