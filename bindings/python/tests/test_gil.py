"""apply releases the GIL: another Python thread runs while a long call is in the core."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import steermap


def test_other_threads_run_during_apply(tmp_path):
    bench = pytest.importorskip("steermap_export.reference.bench")
    from steermap_export.reference import write_file

    path = tmp_path / "big.steer.safetensors"
    write_file(str(path), bench.make_artifact(n=2000, d=256, steps=1))
    s = steermap.read_file(path).prepare()
    rng = np.random.default_rng(0)
    x = rng.normal(size=(20000, 1, 256)).astype(np.float32)

    ticks: list[float] = []
    stop = threading.Event()

    def count():
        while not stop.is_set():
            ticks.append(time.perf_counter())

    t = threading.Thread(target=count)
    t.start()
    try:
        time.sleep(0.02)
        t0 = time.perf_counter()
        s.apply(0, x, 1, 0.5)
        t1 = time.perf_counter()
    finally:
        stop.set()
        t.join()
    assert t1 - t0 > 0.05, "the call is too short to tell"
    lo, hi = t0 + 0.3 * (t1 - t0), t0 + 0.7 * (t1 - t0)
    inside = sum(lo <= v <= hi for v in ticks)
    assert inside > 100, f"the other thread ran {inside} times in the middle of a {t1 - t0:.3f} s call"
