"""Time of one MuJoCo tabletop step (physics + one 64x64 render), per task.

    .venv/bin/python python-export/benchmarks/sim_step.py [--steps 200]

Was a unit-test assertion (< 20 ms; ~1 ms on 2 shared cores); timings belong here.
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=200)
    args = ap.parse_args(argv)
    from steermap_export.sim import TASK_NAMES, TabletopEnv

    out = {}
    for task in TASK_NAMES:
        env = TabletopEnv(task, max_episode_steps=10**6)
        try:
            env.reset(seed=0)
            env.step(env.expert_action())
            t = time.perf_counter()
            for _ in range(args.steps):
                env.step(env.expert_action())
            out[task] = {"ms_per_step": round(1e3 * (time.perf_counter() - t) / args.steps, 3)}
        finally:
            env.close()
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
