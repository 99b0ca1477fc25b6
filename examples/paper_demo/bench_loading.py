"""Training-sample fetch time, LeRobot's stock frame query vs :mod:`.fast_loading`, side by side.

    cd examples && python -m paper_demo.bench_loading [--demos WORK/demos] [--items 64] [--rounds 2]

Fetches the same random training samples (SmolVLA's delta timestamps: the 10-action chunk, the
image and the state) with each query in turn, ``--rounds`` times, checks the values are equal,
and prints seconds per sample, the ratio and the machine load. Without ``--demos`` it records
8 scripted demonstrations into a temporary folder first.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--demos", default=None, help="a LeRobotDataset written by paper_demo.train (WORK/demos)")
    p.add_argument("--items", type=int, default=64)
    p.add_argument("--rounds", type=int, default=2)
    a = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    import numpy as np
    import torch

    torch.set_num_threads(1)
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from . import fast_loading
    from .training_data import collect

    tmp = None
    root = Path(a.demos) if a.demos else None
    if root is None:
        tmp = tempfile.TemporaryDirectory()
        root = Path(tmp.name) / "demos"
        collect(root, episodes=2, repeats=2, progress=False)
    dt = {"action": [i / 20 for i in range(10)], "observation.images.image": [0], "observation.state": [0]}
    ds = LeRobotDataset("local/paper_demo_demos", root=root, delta_timestamps=dt, video_backend="pyav")
    idx = np.random.default_rng(0).integers(0, len(ds), a.items).tolist()
    n = fast_loading.check_identical(ds, idx)
    times: dict[str, list[float]] = {"stock": [], "fast": []}
    for _ in range(a.rounds):
        for name in ("stock", "fast"):
            (fast_loading.install if name == "fast" else fast_loading.uninstall)()
            t = time.perf_counter()
            for i in idx:
                ds[i]
            times[name].append((time.perf_counter() - t) / len(idx))
    fast_loading.uninstall()
    s, f = min(times["stock"]), min(times["fast"])
    print(f"dataset {root}: {len(ds)} frames; {n} queried tensors identical")
    print(f"stock query: {1e3 * s:.2f} ms/sample; fast query: {1e3 * f:.2f} ms/sample; ratio {s / f:.1f}x")
    print(f"(best of {a.rounds} rounds of {a.items} samples; load average {os.getloadavg()})")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
