"""The paper demo's report: ``report.md``, the alpha-sweep plot and the per-feature box plots."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .envs import TASKS
from .stages import DIRECTIONS, FEATURES

__all__ = ["fmt_p", "plot_features", "sweep_plot", "write_report"]


def fmt_p(p):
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
                ax.annotate(
                    f"α={p['alpha']:g}{'*' if sig else ''}",
                    (xi, yi),
                    textcoords="offset points",
                    xytext=(4, 4),
                    fontsize=8,
                )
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
    L.append(
        f"Run {res['started']} on {res['machine']}, wall time {res['wall_s']:.0f} s"
        f"{' (--quick)' if res['quick'] else ''}. Policy: `{res['checkpoint']}` "
        f"(held-out success when trained: {res.get('trained_success')}). Tasks {', '.join(TASKS)}; "
        f"fit on {res['n_fit_episodes']} baseline rollouts from training init states "
        f"({'successful episodes only' if res['fit_success_only'] else 'all episodes: too few succeeded'}); evaluated on "
        f"{res['n_eval_episodes']} held-out init states (paired: same state and noise seed per condition). "
        "Steering at layer -2 of the action expert, every flow-matching step, the executed tokens; "
        "in-policy backend: the native runtime (the `steermap` wheel), every call checked against the Python reference.\n"
    )
    L.append(
        "Per-episode features (the paper's): speed = mean over frames of |a_xyz|; z-displacement = "
        "sum over frames of |dz|. p: paired t-test vs baseline. DiMaS uses exact OT (`emd`); the "
        "paper uses `pot-lowrank`. α = 0.5 for every method here (the paper's appendix uses α = 1 for "
        "the linear baselines).\n"
    )
    b = res["baseline"]
    L.append(
        f"Baseline: success {100 * b['success_rate']:.0f} %, speed {b['speed']:.3f}, "
        f"z-displacement {b['z-displacement']:.3f}.\n"
    )
    L.append(
        "| feature | method | direction | α | SR base | SR steered | feature base | steered | change | p | "
        "gate fired | frames/episode base → steered | intended direction, p < 0.01 |"
    )
    L.append("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in res["rows"]:
        ok = "yes" if r["intended_significant"] else "no"
        L.append(
            f"| {r['feature']} | {r['method']} | {r['direction']} | {r['alpha']:g} | "
            f"{100 * r['sr_base']:.0f} % | {100 * r['success_rate']:.0f} % | {r['base_mean']:.3f} | "
            f"{r['mean']:.3f} | {r['delta_pct']:+.1f} % | {fmt_p(r['p_value'])} | "
            f"{'n/a' if r['gate_fire_rate'] is None else f'{100 * r["gate_fire_rate"]:.0f} %'} | "
            f"{r['frames_base']:.0f} → {r['frames']:.0f} | {ok} |"
        )
    L.append("")
    L.append("## Verdict (what this run measured)\n")
    for r in res["rows"]:
        if r["method"] != "dimas":
            continue
        moved = "shifted" if r["intended_significant"] else "did not significantly shift"
        L.append(
            f"- DiMaS {r['feature']} {r['direction']}: {moved} the feature in the intended direction "
            f"({r['delta_pct']:+.1f} %, p = {fmt_p(r['p_value'])}); success rate "
            f"{100 * r['sr_base']:.0f} % → {100 * r['success_rate']:.0f} % "
            f"({100 * (r['success_rate'] - r['sr_base']):+.0f} points); episodes {r['frames_base']:.0f} → "
            f"{r['frames']:.0f} frames on average."
        )
    L.append(
        "\nBoth features are the paper's per-episode definitions: z-displacement accumulates |dz| over the "
        "episode, so a steered policy that fails or dawdles (longer episodes) accumulates more of it; read "
        "it together with the success rate and the episode length.\n"
    )
    L.append("## Alpha sweep (DiMaS)\n")
    L.append("| feature | direction | α | SR | feature mean | change | p | frames/episode |")
    L.append("|---|---|---|---|---|---|---|---|")
    for key, pts in res["sweep"].items():
        f, d = key.split("|")
        for p in pts:
            L.append(
                f"| {f} | {d} | {p['alpha']:g} | {100 * p['success_rate']:.0f} % | {p['mean']:.3f} | "
                f"{p['delta_pct']:+.1f} % | {fmt_p(p['p_value'])} | {p['frames']:.0f} |"
            )
    L.append("\nα = 0 is the baseline run itself (at α = 0 the hooks leave the residual bit-identical).\n")
    L.append("![alpha sweep](alpha-sweep.png)\n")
    for f in FEATURES:
        L.append(f"![{f}]({f}.png)\n")
    L.append("## Checks\n")
    nv = all(v["ok"] for v in res["validate_native"].values())
    wv = all(v["ok"] for v in res["validate_wasm"].values())
    L.append(
        f"- `steermap validate --deep`: {sum(v['ok'] for v in res['validate_native'].values())}/"
        f"{len(res['validate_native'])} valid{'' if nv else ' (FAILURES: see results.json)'}."
    )
    L.append(
        f"- wasm (Node) load + deep validate + prepare: {sum(v['ok'] for v in res['validate_wasm'].values())}/"
        f"{len(res['validate_wasm'])}{'' if wv else ' (FAILURES: see results.json)'}."
    )
    ag = res["agreement"]
    tot = sum(a["calls"] for a in ag.values())
    mx = max((a["max_abs_diff"] for a in ag.values()), default=0.0)
    mism = sum(a["steered_set_mismatches"] for a in ag.values())
    L.append(
        f"- native (in the loop) vs Python reference on every steered call of every steered run: "
        f"{tot} calls ({sum(a['calls_with_steering'] for a in ag.values())} with the gate firing), "
        f"max |diff| = {mx:.1e} (max |diff| / max(1, |value|) = "
        f"{max((a['max_rel_diff'] for a in ag.values()), default=0.0):.1e}; the blend's f32 rounding), "
        f"steered-token sets differing: {mism}."
    )
    L.append("")
    L.append("## How this differs from the paper\n")
    L.append(
        "- Policy: a ~1.2 M-parameter SmolVLA (random-init tiny SmolVLM backbone, expert width 96, "
        "chunk 10, 5 executed actions) trained from scratch for minutes on CPU, not SmolVLA/pi0.5 "
        "fine-tuned on LIBERO.\n- Task: this repository's MuJoCo tabletop (mocap gripper, one cube), "
        "not LIBERO; the state includes the cube and pad positions (privileged state).\n"
        "- Data: tens of rollouts, not thousands; OT with `emd` on a few hundred samples per tail, not "
        "low-rank OT on the paper's sets; α = 0.5 for all methods."
    )
    p = out / "report.md"
    p.write_text("\n".join(L) + "\n")
    return p


def plot_features(conditions: dict, out: Path) -> None:
    """One box plot per feature of the baseline and every steered condition at alpha = 0.5."""
    from steermap_export.lerobot.evaluate import plot, summarize

    for f in FEATURES:
        st = summarize(conditions[f], f)
        plot(conditions[f], st, f, out / f"{f}.png", title=f"{f}: per-episode, held-out init states (α = 0.5)")
