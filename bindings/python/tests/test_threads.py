"""One prepared steerer used from many threads: the same results as one thread."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import steermap
from _vectors import artifact_path, blocks


def test_thread_pool_equals_single_thread():
    s = steermap.read_file(artifact_path("dimas-majority-odd")).prepare()
    n, bs = blocks("dimas-majority-odd", 400, seed=7)
    single = [b.copy() for b in bs]
    want = [s.apply(0, x, n, 0.5) for x in single]
    threaded = [b.copy() for b in bs]
    with ThreadPoolExecutor(8) as pool:
        got = list(pool.map(lambda x: s.apply(0, x, n, 0.5), threaded))
    assert got == want
    for a, b in zip(single, threaded, strict=True):
        assert a.tobytes() == b.tobytes()


def test_threads_with_batches_and_steps():
    s = steermap.read_file(artifact_path("dimas-many-steps")).prepare()
    n, bs = blocks("dimas-many-steps", 40, seed=8)
    work = [(m, np.stack(bs[i : i + 4])) for i in range(0, 40, 4) for m in range(s.num_steps)]
    single = [(m, x.copy()) for m, x in work]
    want = [s.apply(m, x, n, 0.9) for m, x in single]
    threaded = [(m, x.copy()) for m, x in work]
    barrier = threading.Barrier(4)

    def run(i):
        if i < 4:
            barrier.wait()  # at least four calls in flight together
        m, x = threaded[i]
        return s.apply(m, x, n, 0.9)

    with ThreadPoolExecutor(4) as pool:
        got = list(pool.map(run, range(len(threaded))))
    assert got == want
    for (_, a), (_, b) in zip(single, threaded, strict=True):
        assert a.tobytes() == b.tobytes()
