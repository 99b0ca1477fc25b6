"""Paper-sized benchmark artifact and timing of the reference ``Steerer.apply``.

    python -m steermap_export.reference.bench --write PATH [--isotropic]
    python -m steermap_export.reference.bench --time PATH [--iters K]

The artifact matches the paper's setting (Appendix "Computational Cost"): method dimas,
n = 3500 source samples per step, d = 720, one selected token [0], M = 10 steps, Platt-calibrated
linear gate. Default data are structured like residual-stream activations: a low-rank signal
with a decaying spectrum, a few large-magnitude outlier dimensions, and isotropic noise, with
the behavioural feature along one direction. ``--isotropic`` writes plain isotropic Gaussian
data instead (the worst case for pruning-based nearest-neighbour search).

``--time`` builds each step's benchmark input from the artifact (a perturbed source row, on
which the gate fires) and prints ``reference_apply_us_per_step=<float>`` (mean wall time of one
``apply`` call with the gate firing, averaged over all steps).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from . import builder
from .apply import Steerer
from .artifact import Artifact
from .codec import read_file, write_file
from .synth import CREATED_AT

N, D, M, RANK = 3500, 720, 10, 32
SEED = 7200


def make_artifact(isotropic: bool = False, n: int = N, d: int = D, steps: int = M) -> Artifact:
    rng = np.random.default_rng([SEED, int(isotropic)])
    u = rng.normal(size=d)
    u /= np.linalg.norm(u)
    rank = min(RANK, max(1, d // 2))
    if not isotropic:
        basis = np.linalg.qr(rng.normal(size=(d, rank)))[0].T  # rank x d, orthonormal rows
        spectrum = 3.0 * 0.85 ** np.arange(rank)
        offset = np.zeros(d)
        outliers = rng.choice(d, size=6, replace=False)
        offset[outliers] = rng.normal(scale=20.0, size=6)
    man = builder.new_manifest(
        policy_id="lerobot/smolvla_libero",
        policy_type="smolvla",
        hook="model.vlm_with_expert.lm_expert.layers.14",
        layer=14,
        hidden_size=d,
        num_steps=steps,
        tokens=[0],
        feature_name="speed",
        feature_definition="sqrt(dx^2+dy^2+dz^2)",
        tau=0.25,
        q_low=0.05,
        q_high=0.35,
        direction="decrease",
        method="dimas",
        alpha=0.5,
        calibration="platt",
        threshold=0.5,
        created_at=CREATED_AT,
        provenance={
            "exporter": "steermap_export.reference.bench",
            "data": "synthetic isotropic Gaussian" if isotropic else "synthetic low-rank-plus-noise activations",
        },
    )
    tensors: dict = {}
    for m in range(steps):
        if isotropic:
            X = rng.normal(size=(n, d)) + 2.0 * u
            Y = X - 4.0 * u + 0.3 * rng.normal(size=(n, d))
        else:
            Z = rng.normal(size=(n, rank)) * spectrum
            X = Z @ basis + offset + 0.3 * rng.normal(size=(n, d)) + 2.0 * u
            Y = X - 4.0 * u + (0.2 * rng.normal(size=(n, rank)) * spectrum) @ basis
        w = 1.5 * u + 0.01 * rng.normal(size=d)
        b = -float(w @ offset) if not isotropic else 0.0
        tensors |= builder.gate_tensors(m, w, [b], platt=(-2.0 - 0.1 * m, 0.2))
        tensors |= builder.dimas_tensors(m, X, Y)
    return Artifact(man, tensors)


def bench_inputs(artifact: Artifact) -> list[np.ndarray]:
    """One input per step: a perturbed source row on which the gate fires."""
    rng = np.random.default_rng(SEED + 1)
    s = Steerer(artifact)
    inputs = []
    for m in range(artifact.num_steps):
        X = artifact.f32(f"steps.{m}.source")
        h = (X[X.shape[0] // 2] + 0.05 * rng.normal(size=X.shape[1])).astype(np.float32)
        _, steered = s.apply(m, h, 1, 0.5)
        if steered != [0]:
            raise SystemExit(f"benchmark input does not fire the gate at step {m}")
        inputs.append(h)
    return inputs


def time_apply(artifact: Artifact, iters: int) -> float:
    s = Steerer(artifact)
    inputs = bench_inputs(artifact)
    for m, h in enumerate(inputs):  # warm-up (per-step conversion caches)
        s.apply(m, h, 1, 0.5)
    t0 = time.perf_counter()
    for _ in range(iters):
        for m, h in enumerate(inputs):
            s.apply(m, h, 1, 0.5)
    return (time.perf_counter() - t0) / (iters * len(inputs)) * 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m steermap_export.reference.bench", description=__doc__.split("\n\n")[0])
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--write", metavar="PATH")
    g.add_argument("--time", metavar="PATH")
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--isotropic", action="store_true", help="isotropic Gaussian data (with --write)")
    args = ap.parse_args(argv)
    if args.write:
        a = make_artifact(isotropic=args.isotropic)
        bench_inputs(a)
        write_file(args.write, a)
        print(f"wrote {args.write}")
        return 0
    a = read_file(args.time)
    us = time_apply(a, max(1, args.iters))
    print(f"reference_apply_us_per_step={us:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
