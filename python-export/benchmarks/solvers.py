"""Transport-solver benchmark: native (steermap.ot) and POT side by side, per step.

    nice -n 10 python python-export/benchmarks/solvers.py --n 1000 --n 3500 --out bench-out
    python python-export/benchmarks/solvers.py --table --out bench-out   # markdown table

For each n, synthetic structured data (steermap_export.data.synthetic, d = 720
by default) provides a high and a low tail of exactly n samples each; every
solver maps high -> low (the authors' orientation, one flow-matching step)
through ``steermap_export.fit.transport.solve`` with its exporter defaults, so
the time per step includes the cost matrix. Pairs run back to back in the same
process (native first, then its POT twin), so their ratio is measured under the
same machine load: compare times only within one run. Barycentric images are
compared with the POT twin's and with the exact (native emd) images: mean over
source rows of ||img - img_ref|| / ||img_ref||. Results (and images) are saved
per (n, solver) under --out, so a long run can be resumed or tabulated while
another is still going.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from steermap_export.data.features import speed
from steermap_export.data.synthetic import make_synthetic
from steermap_export.fit.tails import compute_tails
from steermap_export.fit.transport import solve

#: native solver -> its POT twin
PAIRS = {"emd": "pot-emd", "sinkhorn": "pot-sinkhorn", "lowrank": "pot-lowrank"}
SOLVER_ORDER = ("emd", "pot-emd", "sinkhorn", "pot-sinkhorn", "lowrank", "pot-lowrank")


def tails_data(n: int, d: int, seed: int):
    frames = 40
    episodes = int(np.ceil(4.4 * n / frames)) + 1
    data = make_synthetic(
        d=d, num_steps=1, n_suites=1, tasks_per_suite=1, episodes_per_task=episodes, frames=frames, seed=seed
    )
    phi = speed(data.action)
    t = compute_tails(phi, 0.25)
    if len(t.high) < n or len(t.low) < n:
        raise SystemExit(f"not enough tail samples ({len(t.high)}, {len(t.low)}) for n={n}")
    X = np.asarray(data.hidden[0], dtype=np.float64)
    return X[t.high[:n]], X[t.low[:n]]


def run(n: int, d: int, solvers, out: Path, seed: int, params: dict):
    out.mkdir(parents=True, exist_ok=True)
    Xh, Xl = tails_data(n, d, seed)
    for name in solvers:
        res_file = out / f"n{n}-{name}.json"
        if res_file.exists():
            print(f"[skip] {res_file} exists", flush=True)
            continue
        load0 = os.getloadavg()[0]
        print(f"[run] n={n} d={d} solver={name} (load {load0:.2f}) ...", flush=True)
        t0 = time.perf_counter()
        c0 = time.process_time()
        res = solve(name, Xh, Xl, params.get(name))
        dt = time.perf_counter() - t0
        cpu = time.process_time() - c0
        load1 = os.getloadavg()[0]
        img = res.plan.barycentric(Xl)
        np.save(out / f"n{n}-{name}-images.npy", img)
        info = {k: v for k, v in res.info.items() if k != "params"}
        rec = {
            "n": n,
            "d": d,
            "solver": name,
            "seconds": dt,
            "cpu_seconds": cpu,
            "load": [load0, load1],
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "params": res.info["params"],
            "info": info,
        }
        res_file.write_text(json.dumps(rec, default=float, indent=1) + "\n")
        print(
            f"[done] n={n} solver={name} {dt:.2f}s (cpu {cpu:.2f}s, load {load0:.2f}-{load1:.2f}) converged={info.get('converged')} "
            f"marginal_error={info.get('marginal_error'):.2e}",
            flush=True,
        )


def rel_diff(a, b):
    return float(np.mean(np.linalg.norm(a - b, axis=1) / np.linalg.norm(b, axis=1)))


def table(out: Path) -> str:
    recs = {}
    for f in sorted(out.glob("n*-*.json")):
        r = json.loads(f.read_text())
        recs[(r["n"], r["solver"])] = r
    lines = [
        "| n = m | d | solver | fit time / step (s) | CPU (s) | load (1 min) | speed-up vs POT twin | converged "
        "| marginal error (L1) | img diff vs POT twin | img diff vs emd |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    twin_of = {**PAIRS, **{v: k for k, v in PAIRS.items()}}
    for n in sorted({k[0] for k in recs}):
        imgs = {}
        for s in SOLVER_ORDER:
            p = out / f"n{n}-{s}-images.npy"
            if p.exists():
                imgs[s] = np.load(p).astype(np.float64)
        for s in SOLVER_ORDER:
            r = recs.get((n, s))
            if r is None:
                continue
            twin = twin_of[s]
            native = s in PAIRS
            speed_up = ""
            if native and (n, twin) in recs:
                speed_up = f"{recs[(n, twin)]['seconds'] / r['seconds']:.1f}x"
            tw = f"{rel_diff(imgs[s], imgs[twin]):.2e}" if (native and twin in imgs and s in imgs) else ""
            em = f"{rel_diff(imgs[s], imgs['emd']):.4f}" if ("emd" in imgs and s != "emd") else ""
            info = r["info"]
            extra = ""
            if "sinkhorn" in s:
                extra = f" ({info.get('iterations')} it)"
            cpu = f"{r['cpu_seconds']:.2f}" if "cpu_seconds" in r else ""
            load = "–".join(f"{x:.1f}" for x in r.get("load", []))
            lines.append(
                f"| {n} | {r['d']} | {s} | {r['seconds']:.2f}{extra} | {cpu} | {load} | {speed_up} | "
                f"{info.get('converged')} | "
                f"{info.get('marginal_error'):.2e} | {tw} | {em} |"
            )
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, action="append", help="samples per tail (repeatable)")
    ap.add_argument("--d", type=int, default=720)
    ap.add_argument("--solvers", default="emd,pot-emd,sinkhorn,pot-sinkhorn")
    ap.add_argument("--out", type=Path, default=Path("bench-out"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--params", default="{}", help="JSON {solver: {param: value}} overrides")
    ap.add_argument("--table", action="store_true", help="print the markdown table of the results in --out")
    a = ap.parse_args(argv)
    if a.n:
        for n in a.n:
            run(n, a.d, [s for s in a.solvers.split(",") if s], a.out, a.seed, json.loads(a.params))
    if a.table or not a.n:
        print(table(a.out))


if __name__ == "__main__":
    sys.exit(main())
