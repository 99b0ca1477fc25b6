"""Before any training: can the feature tails see the designed behaviour? (scripted expert only).

    python examples/paper_demo/tail_check.py [--out examples/paper_demo/results]

Replays the demonstrations' distribution (:func:`.training_data.collect`'s draws: per episode a
horizontal speed ``s``, a vertical speed ``v`` and a lift/carrying height ``h``) with the
scripted expert, no policy and no rendering, and cuts every per-frame feature into the
paper's tails (tau = 0.25, ``phi < q_low`` / ``phi > q_high`` over all frames, as the fit does).
Per task phase (the expert's :attr:`~steermap_export.sim.env.TabletopEnv.expert_phase`) it
reports how many frames fall in each tail and the mean episode parameter of those frames:

* z-displacement (|dz| per action): in the same phase, high-tail frames must come from
  episodes that move vertically faster (higher ``v``) than low-tail frames;
* speed (||dxyz|| per action): the slow tail must not be only grasp/release frames (phases
  that must be slow), and in the travelling phases slow-tail frames must come from slower
  episodes (lower ``s``);
* the lift task must not end at a fixed height (the cube's final height varies).

Writes ``tail-check.json`` and ``tail-check.md``; exits 1 if a check fails. The test
``python-export/tests/test_paper_demo_tails.py`` runs :func:`check` on fewer episodes.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

TRAVEL = ("approach", "transport")  # phases with horizontal travel
VERTICAL = ("approach", "descend", "lift", "transport", "lower")  # phases with vertical motion
MUST_BE_SLOW = ("grasp", "release")


def expert_frames(episodes: int = 40, repeats: int = 2, seed: int = 0, tasks=("lift", "place")) -> dict:
    """Per-frame arrays of the scripted expert over the demonstrations' draws (same order as
    :func:`.training_data.collect`): phase, s, v, h, action, episode id, and per-episode end heights."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from paper_demo.envs import seed_of
    from paper_demo.training_data import HEIGHT, SPEED, VERTICAL_SPEED
    from steermap_export.sim.env import TabletopEnv

    rng = np.random.default_rng(seed)
    envs = {t: TabletopEnv(t, obs_type="agent_pos") for t in tasks}
    rows: dict[str, list] = {k: [] for k in ("phase", "task", "s", "v", "h", "action", "episode")}
    ends, ok = [], []
    ep = 0
    for _ in range(repeats):
        for task in tasks:
            for i in range(episodes):
                env = envs[task]
                env.reset(seed=seed_of(task, i))
                s, h, v = float(rng.uniform(*SPEED)), float(rng.uniform(*HEIGHT)), float(rng.uniform(*VERTICAL_SPEED))
                info = {"is_success": False}
                for _ in range(env._max_episode_steps):
                    a = env.expert_action(speed=s, height=h, vertical=v)
                    for k, val in (
                        ("phase", env.expert_phase),
                        ("task", task),
                        ("s", s),
                        ("v", v),
                        ("h", h),
                        ("action", a),
                        ("episode", ep),
                    ):
                        rows[k].append(val)
                    _, _, term, trunc, info = env.step(a)
                    if term or trunc:
                        break
                ends.append((task, float(env.cube_pos[2])))
                ok.append(bool(info["is_success"]))
                ep += 1
    for e in envs.values():
        e.close()
    out = {k: np.asarray(v) for k, v in rows.items()}
    out["end_height"] = ends
    out["success"] = ok
    return out


def _tails(phi: np.ndarray, tau: float = 0.25):
    ql, qh = np.quantile(phi, [tau, 1 - tau])
    return phi < ql, phi > qh, float(ql), float(qh)


def _mean(x):
    return float(np.mean(x)) if len(x) else None


def per_phase(fr: dict, phi: np.ndarray) -> dict:
    lo, hi, ql, qh = _tails(phi)
    phases = {}
    for p in sorted(set(fr["phase"])):
        m = fr["phase"] == p
        phases[p] = {
            "frames": int(m.sum()),
            "high_tail": int((hi & m).sum()),
            "low_tail": int((lo & m).sum()),
            "s_high": _mean(fr["s"][hi & m]),
            "s_low": _mean(fr["s"][lo & m]),
            "v_high": _mean(fr["v"][hi & m]),
            "v_low": _mean(fr["v"][lo & m]),
            "low_tail_exact_zero": int((lo & m & (phi == 0)).sum()),
        }
    return {"q_low": ql, "q_high": qh, "n_low": int(lo.sum()), "n_high": int(hi.sum()), "phases": phases}


def check(episodes: int = 40, repeats: int = 2, seed: int = 0) -> dict:
    """Every number of the report and the pass/fail of each check."""
    fr = expert_frames(episodes, repeats, seed)
    a = fr["action"].astype(np.float64)
    z = per_phase(fr, np.abs(a[:, 2]))
    sp = per_phase(fr, np.linalg.norm(a[:, :3], axis=1))
    lift_end = np.array([h for t, h in fr["end_height"] if t == "lift"])
    checks = {}
    # z: in every phase with vertical motion and >= 10 frames in each tail, v(high) > v(low) + 0.1
    zc = {
        p: d["v_high"] - d["v_low"]
        for p, d in z["phases"].items()
        if p in VERTICAL and d["high_tail"] >= 10 and d["low_tail"] >= 10
    }
    checks["z_high_tail_faster_vertical_within_phase"] = {
        "gap_v_high_minus_low": zc,
        "ok": len(zc) >= 3 and all(g > 0.1 for g in zc.values()),
    }
    hi_phases = [p for p, d in z["phases"].items() if d["high_tail"] >= 0.05 * z["n_high"]]
    checks["z_high_tail_not_one_phase"] = {"phases_with_5pct_of_high_tail": hi_phases, "ok": len(hi_phases) >= 3}
    slow_forced = sum(sp["phases"].get(p, {}).get("low_tail", 0) for p in MUST_BE_SLOW)
    checks["speed_slow_tail_not_only_grasp_release"] = {
        "fraction_grasp_release": slow_forced / max(1, sp["n_low"]),
        "ok": slow_forced / max(1, sp["n_low"]) < 0.5,
    }
    sc = {p: sp["phases"][p]["s_high"] - sp["phases"][p]["s_low"] for p in TRAVEL if p in sp["phases"]}
    checks["speed_tails_differ_in_speed_within_travel"] = {
        "gap_s_high_minus_low": sc,
        "ok": len(sc) == len(TRAVEL) and all(g > 0.2 for g in sc.values()),
    }
    checks["lift_end_height_varies"] = {
        "min": float(lift_end.min()),
        "max": float(lift_end.max()),
        "std": float(lift_end.std()),
        "ok": float(lift_end.std()) > 0.02,
    }
    return {
        "episodes": len(fr["success"]),
        "frames": int(len(fr["phase"])),
        "scripted_success": float(np.mean(fr["success"])),
        "z-displacement": z,
        "speed": sp,
        "checks": checks,
        "ok": all(c["ok"] for c in checks.values()),
    }


def _fmt(x):
    return "-" if x is None else f"{x:.2f}"


def markdown(res: dict) -> str:
    out = [
        "# Tail check: the scripted expert alone (no policy)",
        "",
        f"{res['episodes']} scripted episodes (the demonstrations' draws), {res['frames']} frames, "
        f"scripted success {100 * res['scripted_success']:.0f} %. Tails over all frames, tau = 0.25. "
        "`s`/`v`: mean horizontal/vertical speed parameter of the episodes the tail's frames come from.",
        "",
        "Command: `python examples/paper_demo/tail_check.py`",
        "",
    ]
    for feat in ("z-displacement", "speed"):
        d = res[feat]
        out += [
            f"## {feat} (q_low {d['q_low']:.3f}, q_high {d['q_high']:.3f}; {d['n_low']} low, {d['n_high']} high)",
            "",
            "| phase | frames | high tail | low tail | low tail at exactly 0 | s high | s low | v high | v low |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for p, r in d["phases"].items():
            out.append(
                f"| {p} | {r['frames']} | {r['high_tail']} | {r['low_tail']} | {r['low_tail_exact_zero']} | "
                f"{_fmt(r['s_high'])} | {_fmt(r['s_low'])} | {_fmt(r['v_high'])} | {_fmt(r['v_low'])} |"
            )
        out.append("")
    out += ["## Checks", ""]
    for name, c in res["checks"].items():
        detail = {k: v for k, v in c.items() if k != "ok"}
        out.append(f"- **{'pass' if c['ok'] else 'FAIL'}** `{name}`: {json.dumps(detail, default=_fmt)}")
    out.append("")
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"))
    p.add_argument("--episodes", type=int, default=40, help="init states per task")
    a = p.parse_args(argv)
    res = check(a.episodes)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "tail-check.json").write_text(json.dumps(res, indent=2))
    (out / "tail-check.md").write_text(markdown(res))
    print(markdown(res))
    return 0 if res["ok"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
