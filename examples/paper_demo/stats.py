"""Every p-value and table row of the demo, recomputed from the per-episode CSV alone.

    python examples/paper_demo/stats.py examples/paper_demo/results/episodes.csv [--out DIR]

The pipeline writes ``episodes.csv`` (one line per episode: policy seed, setting, condition,
task, init state, success, frames, features, gate firing rate, perturbation size) and then calls
:func:`table` on it, so the committed table is this script's output.

Statistics: each steered or prompted episode is paired with the baseline episode of the same
policy seed, task and init state (same env seed and flow noise); the test is the paired t-test
(``scipy.stats.ttest_rel``) over all pairs of all policy seeds; Holm's step-down correction
(family-wise 0.05) runs over every test in the table. A row "moves the feature as intended"
when its change has the intended sign and its Holm-corrected p is below 0.05.

A second family, :func:`contrasts`, asks whether a method does more than its null control and
whether its direction matters: each method episode is paired with its null's episode (and
each "decrease" episode with the same row's "increase" episode) of the same policy seed,
setting, task and init state (the same env seed and flow noise again), the difference is given
in % of the baseline mean over those pairs, and Holm runs over this family separately. DiMaS is
also compared with the target-mean blend (the audit's hypothesis that the paper's solver
behaves like it); that comparison has no intended sign.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
from pathlib import Path

import numpy as np

#: feature -> the per-episode metrics tested for it (the paper's first)
METRICS = {"speed": ("speed",), "z-displacement": ("z_sum", "z_per_frame")}
METRIC_LABEL = {
    "speed": "mean speed per frame (paper)",
    "z_sum": "accumulated |dz| (paper)",
    "z_per_frame": "mean |dz| per frame",
}
FAMILY_ALPHA = 0.05
#: (row, the row it is compared with, what that row is): a method against the null fitted beside
#: it (same gate, same alpha; shuffled labels or a random direction of the same norm), and DiMaS
#: against the target-mean control
CONTRASTS = (
    ("dimas", "dimas-shuffled", "null"),
    ("mean-difference", "random-direction", "null"),
    ("vlm-mean-difference", "vlm-random-direction", "null"),
    ("dimas", "target-mean", "control"),
)
COLUMNS = (
    "policy_seed",
    "setting",
    "feature",
    "direction",
    "row",
    "kind",
    "alpha",
    "task",
    "init_state",
    "env_seed",
    "success",
    "frames",
    "speed",
    "z_sum",
    "z_per_frame",
    "gate_fire_rate",
    "mean_dh",
    "mean_h",
    "steered_fraction",
)


#: the columns read back as floats (the rest are ints, a bool or strings)
FLOAT_COLUMNS = COLUMNS[COLUMNS.index("frames") :] + ("alpha",)


def read_csv(path) -> list[dict]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        for k in FLOAT_COLUMNS:
            r[k] = float(r[k]) if r.get(k) not in (None, "") else float("nan")
        r["success"] = r["success"] in ("1", "True", "true")
        r["policy_seed"], r["setting"], r["init_state"] = int(r["policy_seed"]), int(r["setting"]), int(r["init_state"])
    return rows


def _csv_row(r: dict) -> dict:
    return {
        k: (f"{v:.9g}" if isinstance(v, float) else int(v) if isinstance(v, bool) else v)
        for k, v in r.items()
        if k in COLUMNS
    }


def write_csv(path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(_csv_row(r))


def append_csv(path, rows: list[dict]) -> None:
    """Append ``rows`` to the CSV at ``path`` (written with the header first if it is new), in
    :func:`write_csv`'s format, flushed: a resumable run's record of finished episodes."""
    path = Path(path)
    new = not path.exists() or path.stat().st_size == 0
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        if new:
            w.writeheader()
        for r in rows:
            w.writerow(_csv_row(r))
        f.flush()
        os.fsync(f.fileno())


def read_complete_csv(path) -> list[dict]:
    """:func:`read_csv` of a CSV that a killed run may have left with a cut last line: that line
    is dropped from the file (the episode is run again), the complete rows are returned."""
    path = Path(path)
    if not path.exists():
        return []
    text = path.read_text()
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
        path.write_text(text)
    return read_csv(path) if text else []


def holm(p: list[float]) -> list[float]:
    """Holm's step-down adjusted p-values (monotone, capped at 1), in the input order."""
    order = np.argsort(p, kind="stable")
    m = len(p)
    adj = np.empty(m)
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, (m - rank) * p[i])
        adj[i] = min(1.0, running)
    return adj.tolist()


def paired_t(base: np.ndarray, other: np.ndarray) -> float:
    from scipy import stats

    d = other - base
    if len(d) < 2:
        return float("nan")
    if np.allclose(d, d[0]):
        return 1.0 if d[0] == 0 else 0.0
    return float(stats.ttest_rel(other, base).pvalue)


def _mean(x) -> float:
    x = [v for v in x if not (isinstance(v, float) and math.isnan(v))]
    return float(np.mean(x)) if x else float("nan")


def table(rows: list[dict]) -> list[dict]:
    """One entry per (setting, feature, direction, row, metric), with Holm over all of them."""
    base = {(r["policy_seed"], r["task"], r["init_state"]): r for r in rows if r["row"] == "baseline"}
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        if r["row"] != "baseline":
            groups.setdefault((r["setting"], r["feature"], r["direction"], r["row"]), []).append(r)
    out = []
    for (setting, feature, direction, row), eps in groups.items():
        pairs = [(base[(e["policy_seed"], e["task"], e["init_state"])], e) for e in eps]
        seeds = sorted({e["policy_seed"] for e in eps})
        for metric in METRICS[feature]:
            b = np.array([p[0][metric] for p in pairs])
            s = np.array([p[1][metric] for p in pairs])
            bm = float(b.mean())
            delta = float((s - b).mean())
            sign = -1 if direction == "decrease" else 1
            per_seed = {}
            for sd in seeds:
                idx = [i for i, p in enumerate(pairs) if p[1]["policy_seed"] == sd]
                per_seed[sd] = 100 * float((s[idx] - b[idx]).mean()) / float(b[idx].mean())
            mean_dh = _mean([e["mean_dh"] for e in eps])
            out.append(
                {
                    "setting": setting,
                    "feature": feature,
                    "direction": direction,
                    "row": row,
                    "kind": eps[0]["kind"],
                    "alpha": eps[0]["alpha"],
                    "metric": metric,
                    "n_pairs": len(pairs),
                    "policy_seeds": seeds,
                    "success_rate": float(np.mean([e["success"] for e in eps])),
                    "success_rate_base": float(np.mean([p[0]["success"] for p in pairs])),
                    "base_mean": bm,
                    "mean": float(s.mean()),
                    "delta_pct": 100 * delta / bm if bm else float("nan"),
                    "delta_pct_per_seed": per_seed,
                    "p": paired_t(b, s),
                    "gate_fire_rate": _mean([e["gate_fire_rate"] for e in eps]),
                    "mean_dh": mean_dh,
                    "mean_h": _mean([e["mean_h"] for e in eps]),
                    "delta_pct_per_unit_dh": (100 * delta / bm) / mean_dh
                    if mean_dh and not math.isnan(mean_dh)
                    else None,
                    "intended_sign": bool(sign * delta > 0),
                }
            )
    ps = [r["p"] if not math.isnan(r["p"]) else 1.0 for r in out]
    for r, a in zip(out, holm(ps), strict=True):
        r["p_holm"] = a
        r["intended_and_significant"] = bool(r["intended_sign"] and a < FAMILY_ALPHA)
    order = {"paper": 0, "variant": 1, "control": 2, "null": 3, "baseline": 4, "prompt": 5}
    out.sort(key=lambda r: (r["setting"], r["feature"], r["direction"], order.get(r["kind"], 9), r["row"], r["metric"]))
    return out


def contrasts(rows: list[dict]) -> list[dict]:
    """The second family, with Holm over all of it: each row of :data:`CONTRASTS` against the
    other row in the same cell, and every steered row asked to decrease against the same row
    asked to increase (does the direction knob matter?). Episodes are paired by policy seed, task
    and init state; ``delta_pct`` = mean(row − other) in % of the baseline mean of the same
    pairs; ``as_intended``: the difference has the intended sign (further than the null in the
    intended direction; lower when asked to decrease than when asked to increase) and Holm p
    below 0.05 (None for the target-mean comparison, which has no intended sign)."""
    key = ("policy_seed", "task", "init_state")
    base = {tuple(r[k] for k in key): r for r in rows if r["row"] == "baseline"}
    cells: dict[tuple, dict[tuple, dict]] = {}
    for r in rows:
        if r["row"] != "baseline" and r["kind"] != "prompt":
            cells.setdefault((r["setting"], r["feature"], r["direction"], r["row"]), {})[tuple(r[k] for k in key)] = r
    # (setting, feature, label, row, other, kind, cell of the other, intended sign or None)
    pairs = []
    for setting, feature, direction, row in sorted(cells):
        sign = -1 if direction == "decrease" else 1
        for a, other, kind in CONTRASTS:
            if a == row and (setting, feature, direction, other) in cells:
                cell_b = (setting, feature, direction, other)
                pairs.append(
                    (setting, feature, direction, row, other, kind, cell_b, None if kind == "control" else sign)
                )
        if direction == "decrease" and (setting, feature, "increase", row) in cells:
            pairs.append(
                (
                    setting,
                    feature,
                    "decrease − increase",
                    row,
                    row,
                    "direction",
                    (setting, feature, "increase", row),
                    -1,
                )
            )
    out = []
    for setting, feature, label, row, other, kind, cell_b, sign in pairs:
        ea = cells[(setting, feature, "decrease" if kind == "direction" else label, row)]
        eb = cells[cell_b]
        units = sorted(u for u in ea if u in eb and u in base)
        if not units:
            continue
        for metric in METRICS[feature]:
            xa, xb, x0 = (np.array([e[u][metric] for u in units]) for e in (ea, eb, base))
            bm = float(x0.mean())
            delta = float((xa - xb).mean())
            per_seed = {}
            for sd in sorted({u[0] for u in units}):
                idx = [i for i, u in enumerate(units) if u[0] == sd]
                per_seed[sd] = 100 * float((xa[idx] - xb[idx]).mean()) / float(x0[idx].mean())
            out.append(
                {
                    "setting": setting,
                    "feature": feature,
                    "direction": label,
                    "row": row,
                    "other": other if kind != "direction" else f"{row} (increase)",
                    "other_kind": kind,
                    "metric": metric,
                    "n_pairs": len(units),
                    "delta_pct": 100 * delta / bm if bm else float("nan"),
                    "delta_pct_per_seed": per_seed,
                    "p": paired_t(xb, xa),
                    "mean_dh": _mean([ea[u]["mean_dh"] for u in units]),
                    "mean_dh_other": _mean([eb[u]["mean_dh"] for u in units]),
                    "intended_sign": None if sign is None else bool(sign * delta > 0),
                }
            )
    ps = [r["p"] if not math.isnan(r["p"]) else 1.0 for r in out]
    for r, adj in zip(out, holm(ps), strict=True):
        r["p_holm"] = adj
        r["as_intended"] = None if r["intended_sign"] is None else bool(r["intended_sign"] and adj < FAMILY_ALPHA)
    return out


def baseline_summary(rows: list[dict]) -> dict:
    b = [r for r in rows if r["row"] == "baseline"]
    return {
        "episodes": len(b),
        "policy_seeds": sorted({r["policy_seed"] for r in b}),
        "success_rate": float(np.mean([r["success"] for r in b])) if b else float("nan"),
        "success_rate_per_seed": {
            s: float(np.mean([r["success"] for r in b if r["policy_seed"] == s]))
            for s in sorted({r["policy_seed"] for r in b})
        },
        **{m: _mean([r[m] for r in b]) for m in ("speed", "z_sum", "z_per_frame", "frames")},
    }


def fmt_p(p) -> str:
    if p is None or (isinstance(p, float) and math.isnan(p)):
        return "-"
    return "<0.001" if p < 1e-3 else f"{p:.3f}"


def _f(x, spec=".2f") -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def markdown(tab: list[dict], base: dict, cons: list[dict] | None = None) -> str:
    lines = [
        f"Baseline: {base['episodes']} episodes, policy seeds {base['policy_seeds']}, success "
        f"{100 * base['success_rate']:.0f} % (per seed: "
        + ", ".join(f"{s}: {100 * v:.0f} %" for s, v in base["success_rate_per_seed"].items())
        + f"); mean speed {_f(base['speed'], '.3f')}, accumulated |dz| {_f(base['z_sum'])}, "
        f"|dz| per frame {_f(base['z_per_frame'], '.3f')}, {_f(base['frames'], '.1f')} frames.",
        "",
        f"Paired t-test over all pairs; Holm over all {len(tab)} tests of this table (family-wise "
        f"{FAMILY_ALPHA}). ✓ = intended direction and Holm p < {FAMILY_ALPHA}. ‖Δh‖: mean change of the "
        "residual per (call, selected token), gate firing or not; ‖h‖ there is about "
        f"{_f(_mean([r['mean_h'] for r in tab]), '.1f')}.",
        "",
        "| setting | feature | dir | row | kind | α | metric | pairs | SR | change | per seed | p | Holm p | ✓ "
        "| gate | ‖Δh‖ | change per ‖Δh‖ |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in tab:
        ps = ", ".join(f"{v:+.1f}" for v in r["delta_pct_per_seed"].values())
        lines.append(
            f"| {r['setting']} | {r['feature']} | {r['direction']} | {r['row']} | {r['kind']} | {_f(r['alpha'], 'g')} "
            f"| {METRIC_LABEL[r['metric']]} | {r['n_pairs']} | {100 * r['success_rate']:.0f} % "
            f"| {r['delta_pct']:+.1f} % | {ps} | {fmt_p(r['p'])} | {fmt_p(r['p_holm'])} "
            f"| {'✓' if r['intended_and_significant'] else ''} | {_f(r['gate_fire_rate'])} | {_f(r['mean_dh'])} "
            f"| {_f(r['delta_pct_per_unit_dh'], '+.1f')} |"
        )
    if cons:
        lines += [
            "",
            "Each method against its null, DiMaS against the target-mean control, and every steered row asked "
            "to decrease against the same row asked to increase (`decrease − increase`: does the direction "
            "matter?), paired by policy seed, task and init state: difference of the two in % of the baseline "
            f"mean over the same pairs. Holm over these {len(cons)} tests, a family of its own. ✓ = intended "
            "sign (further than the null in the intended direction; lower when asked to decrease) and Holm "
            f"p < {FAMILY_ALPHA}.",
            "",
            "| setting | feature | dir | row | vs | metric | pairs | difference | per seed | p | Holm p | ✓ "
            "| ‖Δh‖ | ‖Δh‖ of the other |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in cons:
            ps = ", ".join(f"{v:+.1f}" for v in r["delta_pct_per_seed"].values())
            lines.append(
                f"| {r['setting']} | {r['feature']} | {r['direction']} | {r['row']} | {r['other']} "
                f"| {METRIC_LABEL[r['metric']]} | {r['n_pairs']} | {r['delta_pct']:+.1f} % | {ps} "
                f"| {fmt_p(r['p'])} | {fmt_p(r['p_holm'])} | {'✓' if r['as_intended'] else ''} "
                f"| {_f(r['mean_dh'])} | {_f(r['mean_dh_other'])} |"
            )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("csv")
    p.add_argument("--out", default=None, help="write table.json and table.md here (default: print)")
    a = p.parse_args(argv)
    rows = read_csv(a.csv)
    tab, base, cons = table(rows), baseline_summary(rows), contrasts(rows)
    md = markdown(tab, base, cons)
    if a.out:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "table.json").write_text(json.dumps({"baseline": base, "rows": tab, "contrasts": cons}, indent=2))
        (out / "table.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
