"""Record the real-activation fixture of the apply benchmark matrix (issue 12).

    MUJOCO_GL=egl nice -n 10 python python-export/benchmarks/record_demo_activations.py \
        [--out core/benches/fixtures/demo-activations.safetensors] [--step 5] [--max-source 3500] \
        [--queries 200]

Rolls the shipped demo policy (``examples/paper_demo/checkpoints/seed0``, a tiny SmolVLA) out in
the demo's MuJoCo tasks with the demo's own capture (:class:`steermap_export.lerobot.hooks.ExpertHooks`
and :func:`steermap_export.lerobot.rollout.run_episode`, layer :data:`paper_demo.stages.LAYER`
= -2, as the demo's ``record_baseline`` does) and keeps, for every executed action, the residual
at the token that produced it at flow-matching step ``--step``: exactly the rows a DiMaS
artifact's ``source`` of that step is fitted from (the paper's pairing).

* ``source``: rows of the fitting rollouts (init states ``0..N_TRAIN_INIT-1`` of each task,
  task by task, episode by episode, frame order; at most ``--max-source`` rows: the first
  ones in that order);
* ``queries``: ``--queries`` rows of held-out episodes (init states from ``HELD_OUT``, never in
  a demonstration or a fitting rollout), taken evenly spaced over all held-out frames recorded.

Output (safetensors, written with :func:`safetensors.numpy.save_file`):

``source``   F32 [n, d]  row-major, C-contiguous
``queries``  F32 [q, d]
``__metadata__``  one key, ``"steermap.fixture"``, a JSON string: policy, checkpoint, layer
    (as given and resolved), hook path, step, num_steps, token pairing, episodes (task, seed,
    frames) of each part, torch/lerobot versions, the git commit. One key only: safetensors
    writes the metadata map in hash order, so a single key keeps the file byte-deterministic.

Deterministic given the seeds: each episode seeds torch with its init-state seed
(``run_episode``), MuJoCo is deterministic, and torch runs on one thread.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "examples"))  # the paper_demo package (an example, not installed)

DEFAULT_OUT = REPO / "core" / "benches" / "fixtures" / "demo-activations.safetensors"
METADATA_KEY = "steermap.fixture"


def git_commit() -> str:
    try:
        out = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True, check=True)
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def record_rows(policy, pre, post, runs, layer: int, step: int, hooks_cls, run_episode, desc: str):
    """Rows (frames x d) at ``step`` of ``layer`` and [(task, seed, frames)] of ``runs``."""
    rows: list[np.ndarray] = []
    episodes: list[dict] = []
    hooks = hooks_cls(policy)
    resolved = hooks.adapter.resolve_layer(policy, layer)
    with hooks:
        hooks.capture(resolved)
        for i, (env, seed) in enumerate(runs):
            t = time.perf_counter()
            ep = run_episode(policy, env, seed, hooks, preprocessor=pre, postprocessor=post)
            env.close()
            acts = [f.activations[resolved][step] for f in ep.frames]
            rows.extend(acts)
            episodes.append({"task": ep.task, "seed": int(seed), "frames": len(acts)})
            print(
                f"{desc} {i + 1}/{len(runs)}: {ep.task!r} seed {seed}: {len(acts)} frames "
                f"({time.perf_counter() - t:.1f} s)",
                flush=True,
            )
    return np.stack(rows).astype(np.float32), episodes, resolved, hooks.adapter.hook_path(policy, resolved)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--step", type=int, default=5, help="flow-matching step (0..M-1)")
    ap.add_argument("--max-source", type=int, default=3500)
    ap.add_argument("--queries", type=int, default=200)
    ap.add_argument("--fit-per-task", type=int, default=None, help="fitting init states per task (default: all)")
    ap.add_argument("--held-out-per-task", type=int, default=4, help="held-out init states per task")
    args = ap.parse_args(argv)

    os.environ.setdefault("MUJOCO_GL", "egl")
    import lerobot
    import torch
    from safetensors.numpy import save_file

    from paper_demo.envs import HELD_OUT, N_TRAIN_INIT, TASKS, DemoEnv, seed_of
    from paper_demo.policy import CHECKPOINT, load_policy
    from paper_demo.stages import LAYER
    from steermap_export.lerobot.hooks import ExpertHooks
    from steermap_export.lerobot.rollout import run_episode

    torch.set_num_threads(1)
    policy, pre, post = load_policy(CHECKPOINT)
    num_steps = int(policy.config.num_steps)
    if not 0 <= args.step < num_steps:
        raise SystemExit(f"--step {args.step} outside 0..{num_steps - 1}")

    n_fit = args.fit_per_task or N_TRAIN_INIT
    fit_runs = [(DemoEnv(t), seed_of(t, i)) for t in TASKS for i in range(n_fit)]
    held_runs = [(DemoEnv(t), seed_of(t, HELD_OUT[i])) for t in TASKS for i in range(args.held_out_per_task)]

    source, fit_eps, resolved, hook = record_rows(
        policy, pre, post, fit_runs, LAYER, args.step, ExpertHooks, run_episode, "fit"
    )
    source = source[: args.max_source]
    held, held_eps, _, _ = record_rows(
        policy, pre, post, held_runs, LAYER, args.step, ExpertHooks, run_episode, "held-out"
    )
    if held.shape[0] < args.queries:
        raise SystemExit(f"only {held.shape[0]} held-out frames for {args.queries} queries: raise --held-out-per-task")
    pick = np.linspace(0, held.shape[0] - 1, args.queries).round().astype(np.int64)
    queries = held[pick]

    meta = {
        "policy": "steermap/paper-demo-tiny-smolvla (tiny SmolVLA, lerobot)",
        "checkpoint": str(CHECKPOINT.relative_to(REPO)),
        "layer": LAYER,
        "layer_resolved": resolved,
        "hook": hook,
        "step": args.step,
        "num_steps": num_steps,
        "tokens": "per frame, the chunk token that produced the executed action (the paper's pairing)",
        "hidden_size": int(source.shape[1]),
        "source": {
            "rows": int(source.shape[0]),
            "init_states": f"0..{n_fit - 1} per task (fitting rollouts)",
            "order": "task, episode, frame; first max_source rows",
            "episodes": fit_eps,
        },
        "queries": {
            "rows": int(queries.shape[0]),
            "init_states": f"HELD_OUT[0..{args.held_out_per_task - 1}] per task (held-out rollouts)",
            "selection": "evenly spaced over the held-out frames (np.linspace, rounded)",
            "episodes": held_eps,
        },
        "versions": {"torch": torch.__version__, "lerobot": getattr(lerobot, "__version__", "?")},
        "commit": git_commit(),
        "script": "python-export/benchmarks/record_demo_activations.py",
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_file(
        {
            "source": np.ascontiguousarray(source, dtype=np.float32),
            "queries": np.ascontiguousarray(queries, dtype=np.float32),
        },
        str(args.out),
        metadata={METADATA_KEY: json.dumps(meta, sort_keys=True)},
    )
    print(
        f"wrote {args.out}: source {list(source.shape)}, queries {list(queries.shape)} F32, "
        f"{args.out.stat().st_size / 1e6:.2f} MB"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
