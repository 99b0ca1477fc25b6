"""Low-rank Sinkhorn benchmark: POT's ``ot.lowrank.lowrank_sinkhorn`` vs the native solver
(``steermap.ot.lowrank_sinkhorn``, same parameters and same numpy-drawn initialisation), one OT
step at the paper's parameters, on the synthetic tails of ``solvers.py`` (d = 720).

    nice -n 10 python python-export/benchmarks/lowrank.py --n 1000 --n 3500 --out bench-lowrank
    nice -n 10 python python-export/benchmarks/lowrank.py --n 3500 --skip-pot --out bench-lowrank
    nice -n 10 python python-export/benchmarks/lowrank.py --n 600 --sides pot,native,native-f32 --reg 1e-2
    python python-export/benchmarks/lowrank.py --table --out bench-lowrank

Sides: ``pot`` (POT, float64), ``native`` (float64 products, POT's arithmetic) and
``native-f32`` (``products="float32"``: the four factor products per outer step in float32).
``--reg``/``--rank``/``--numItermax`` override the paper's parameters (results go to a
subfolder of --out named after the overrides). Per (n, side) it records the fit time, Dykstra iterations (native: exact; POT: number of outer
steps whose Dykstra hit ``numItermax``, from its warnings), and the barycentric-image difference
native vs POT (mean over rows of ||Y - Y_pot|| / ||Y_pot||). Results are saved under --out per
(n, side), so runs can be resumed and tabulated together; only timings of one run (same load)
should be compared.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from solvers import tails_data  # noqa: E402  (same synthetic tails as the solver benchmark)

PAPER = dict(
    reg=1e-4,
    numItermax=5000,
    rank=None,
    alpha=1e-10,
    rescale_cost=True,
    init="random",
    reg_init=0.1,
    seed_init=49,
    gamma_init="rescale",
    stopThr=1e-7,
)


def run_pot(xs, xt, params):
    import ot

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        t0 = time.perf_counter()
        Q, R, g = ot.lowrank.lowrank_sinkhorn(xs, xt, **params)
        dt = time.perf_counter() - t0
    hit = sum("converge" in str(w.message).lower() for w in caught)
    return (Q, R, g), dt, {"steps_at_numItermax": hit, "converged": hit == 0}


def run_native(xs, xt, threads, params, products="float64"):
    from steermap.ot import lowrank_sinkhorn

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        Q, R, g, log = lowrank_sinkhorn(xs, xt, log=True, threads=threads, products=products, **params)
        dt = time.perf_counter() - t0
    inner = log["inner_iterations"]
    info = {
        "dykstra_iterations": int(inner.sum()),
        "steps_at_numItermax": int((inner >= params["numItermax"]).sum()),
        "converged": bool(log["converged"]),
        "marginal_error": float(log["marginal_error"]),
        "threads": threads,
        "products": products,
    }
    return (Q, R, g), dt, info


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, action="append", help="n = m (repeatable; default 1000)")
    ap.add_argument("--d", type=int, default=720)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0, help="native threads (0: all cores)")
    ap.add_argument("--skip-pot", action="store_true", help="same as --sides native")
    ap.add_argument("--sides", default="pot,native", help="comma-separated: pot, native, native-f32")
    ap.add_argument("--reg", type=float, help="override the paper's reg (1e-4)")
    ap.add_argument("--rank", type=int, help="override the paper's rank (min(n, m))")
    ap.add_argument("--numItermax", type=int, help="override the paper's numItermax (5000)")
    ap.add_argument("--out", type=Path, default=Path("bench-lowrank"))
    ap.add_argument("--table", action="store_true", help="print the markdown table of --out and exit")
    args = ap.parse_args()
    if args.table:
        print(table(args.out))
        return
    from steermap.ot import lowrank_barycentric

    params = dict(PAPER)
    tag = []
    for key in ("reg", "rank", "numItermax"):
        if getattr(args, key) is not None:
            params[key] = getattr(args, key)
            tag.append(f"{key}{getattr(args, key)}")
    if tag:
        args.out = args.out / "-".join(tag)
    sides = ["native"] if args.skip_pot else [s for s in args.sides.split(",") if s]
    if not set(sides) <= {"pot", "native", "native-f32"}:
        raise SystemExit(f"unknown side in {sides}")
    args.out.mkdir(parents=True, exist_ok=True)
    for n in args.n or [1000]:
        xs, xt = tails_data(n, args.d, args.seed)
        for name in sides:
            load0 = os.getloadavg()[0]
            print(f"[run] n={n} d={args.d} {name} (load {load0:.2f}) ...", flush=True)
            c0 = time.process_time()
            if name == "pot":
                factors, dt, info = run_pot(xs, xt, params)
            else:
                products = "float32" if name == "native-f32" else "float64"
                factors, dt, info = run_native(xs, xt, args.threads, params, products)
            info["cpu_seconds"] = time.process_time() - c0
            info["load"] = [load0, os.getloadavg()[0]]
            images = lowrank_barycentric(*factors, xt)
            np.save(args.out / f"n{n}-{name}-images.npy", images)
            rec = {
                "n": n,
                "d": args.d,
                "side": name,
                "params": {k: v for k, v in params.items() if k in ("reg", "rank", "numItermax")},
                "seconds": dt,
                "info": info,
                "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
                "machine": f"{platform.machine()}, {len(os.sched_getaffinity(0))} cores",
            }
            (args.out / f"n{n}-{name}.json").write_text(json.dumps(rec, indent=1) + "\n")
            print(f"[done] n={n} {name} {dt:.1f} s {info}", flush=True)
    print(table(args.out))


def table(out: Path) -> str:
    recs = {}
    for f in sorted(out.glob("n*-*.json")):
        r = json.loads(f.read_text())
        recs[(r["n"], r["side"])] = r
    lines = [
        "| n = m | d | side | fit time / step (s) | CPU (s) | load (1 min) | 10 steps (s, 10 x step) | "
        "Dykstra iterations | steps at numItermax | image diff vs POT | speed-up vs POT | image diff vs native |"
        " speed-up vs native |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def rel(y, y0):
        return f"{np.mean(np.linalg.norm(y - y0, axis=1) / np.linalg.norm(y0, axis=1)):.2e}"

    for (n, side), r in sorted(recs.items()):
        pot = recs.get((n, "pot"))
        diff = speed = "—"
        y = np.load(out / f"n{n}-{side}-images.npy")
        if pot and side != "pot":
            diff = rel(y, np.load(out / f"n{n}-pot-images.npy"))
            speed = f"{pot['seconds'] / r['seconds']:.1f}x"
        native = recs.get((n, "native"))
        diff64 = speed64 = "—"
        if native and side == "native-f32":
            diff64 = rel(y, np.load(out / f"n{n}-native-images.npy"))
            speed64 = f"{native['seconds'] / r['seconds']:.1f}x"
        info = r["info"]
        cpu = f"{info['cpu_seconds']:.1f}" if "cpu_seconds" in info else ""
        load = "–".join(f"{x:.1f}" for x in info.get("load", []))
        lines.append(
            f"| {n} | {r['d']} | {side} | {r['seconds']:.1f} | {cpu} | {load} | {10 * r['seconds']:.0f} | "
            f"{info.get('dykstra_iterations', '—')} | {info['steps_at_numItermax']} | {diff} | {speed} | "
            f"{diff64} | {speed64} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    main()
