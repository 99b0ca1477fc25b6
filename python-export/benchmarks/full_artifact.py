"""A whole DiMaS artifact, end to end: every flow step's gate and transport map, as a user fits it.

    python python-export/benchmarks/full_artifact.py --n 3500 --steps 10 --out bench-full
    python python-export/benchmarks/full_artifact.py --n 300 --d 64 --steps 3   # smoke run

Synthetic structured data (``steermap_export.data.synthetic``, d = 720 by default) with enough
frames that every step's training tails hold at least ``--n`` rows; ``fit_artifact`` then fits
the paper's recipe (tau 0.25, linear-SVM gate with Platt calibration, the ``--solver`` map on
exactly ``--n`` samples per tail, i.e. ``TailConfig(max_samples=n)``), with the steps in
``--jobs`` worker processes (default: one per core). Reports the wall time of the whole fit
(data generation and writing excluded; the workers fork from a fork server, so their CPU time is
not this process's to read), the machine load before and after, and per step the solver's
iterations from the artifact's provenance. The issue's target is the paper-sized case:
``--n 3500 --steps 10`` with the paper's solver (``lowrank``) in under 5 minutes on this 2-core
machine; run it on a quiet machine, it is one measurement, not a comparison.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from steermap_export.data.synthetic import make_synthetic
from steermap_export.fit import FitConfig, SolverConfig, TailConfig, fit_artifact, write_artifact

FRAMES = 40
#: training rows per frame that reach one tail: tau 0.25 x 80 % training episodes x 85 % successful
TAIL_SHARE = 0.25 * 0.8 * 0.85


def make_data(n: int, d: int, steps: int, seed: int):
    episodes = int(np.ceil(1.15 * n / TAIL_SHARE / FRAMES))
    return make_synthetic(
        d=d, num_steps=steps, n_suites=1, tasks_per_suite=1, episodes_per_task=episodes, frames=FRAMES, seed=seed
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=3500, help="OT samples per tail and step")
    ap.add_argument("--d", type=int, default=720)
    ap.add_argument("--steps", type=int, default=10, help="flow-matching steps (all fitted)")
    ap.add_argument("--solver", default="lowrank")
    ap.add_argument("--params", default="{}", help="JSON merged over the solver defaults")
    ap.add_argument("--jobs", type=int, default=None, help="step worker processes (default: the CPU count)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="write result.json and the artifact here")
    a = ap.parse_args(argv)

    data = make_data(a.n, a.d, a.steps, a.seed)
    cfg = FitConfig(
        method="dimas",
        direction="decrease",
        feature="speed",
        seed=a.seed,
        jobs=a.jobs,
        solver=SolverConfig(a.solver, json.loads(a.params) or None),
        tails=TailConfig(max_samples=a.n),
    )
    load0 = os.getloadavg()[0]
    print(f"[full-artifact] n={a.n} d={a.d} steps={a.steps} solver={a.solver} (load {load0:.2f}) ...", flush=True)
    t0 = time.perf_counter()
    art = fit_artifact(data, cfg, progress=True)
    wall = time.perf_counter() - t0
    load1 = os.getloadavg()[0]
    prov = art.manifest["provenance"]
    samples = prov["samples"]
    result = {
        "n": a.n,
        "d": a.d,
        "steps": a.steps,
        "solver": a.solver,
        "params": prov["solver"].get("params"),
        "jobs": a.jobs,
        "seconds": wall,
        "seconds_per_step": wall / a.steps,
        "load": [load0, load1],
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "source_samples": samples["source"],
        "target_samples": samples["target"],
        "solver_per_step": prov["solver"].get("per_step"),
        "gate_accuracy": prov["gate_accuracy"],
    }
    print(
        f"[full-artifact] {wall:.1f} s wall ({wall / a.steps:.1f} s per step), "
        f"load {load0:.2f}-{load1:.2f}; samples per step {samples['source']} -> {samples['target']}",
        flush=True,
    )
    if a.out:
        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "result.json").write_text(json.dumps(result, indent=1, default=float) + "\n")
        write_artifact(a.out / "artifact.steer.safetensors", art)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
