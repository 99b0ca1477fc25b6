"""Learning curves of the image-only variant (``train --observation image-only``) beside the privileged policy.

Every checkpoint a ``lerobot_train`` run kept (``RUN/checkpoints/NNNNNN/pretrained_model``, one per
``--save_freq`` steps) is run on the held-out init states (:func:`.policy.success_rate`, the
observation taken from the checkpoint's state size) and appended to a CSV; ``plot`` draws the
curves. Rows already in the CSV are not evaluated again, so ``eval`` can be rerun while training
goes on::

    cd examples
    python -m paper_demo.image_only eval --run ../out/image-only/work/run-seed0 --policy image-only \\
        --log ../out/image-only/train.log --csv paper_demo/results/image-only-curve.csv
    python -m paper_demo.image_only eval --run ../outputs/h-demo-train/run-seed1 --policy privileged --seed 1 \\
        --csv paper_demo/results/image-only-curve.csv
    python -m paper_demo.image_only plot --csv paper_demo/results/image-only-curve.csv \\
        --png paper_demo/results/image-only-curve.png

``fixed-image`` is the control of whether a policy uses its camera at all: the same held-out
episodes with every observed image replaced by one fixed frame (the first frame of the task's
training init state 0), the state left as observed::

    python -m paper_demo.image_only fixed-image --checkpoint paper_demo/checkpoints/seed0 \
        --csv paper_demo/results/image-only-fixed-image.csv

``train-states`` runs a checkpoint on the first init states of the *training* split (those of the
demonstrations) instead, to tell a generalisation gap from underfitting::

    python -m paper_demo.image_only train-states --checkpoint ../out/image-only/work/run-seed0/checkpoints/003000/pretrained_model \
        --csv paper_demo/results/image-only-train-states.csv

``--offset`` adds to the step of a later stage (a ``--finetune`` run counts its steps from 0).
``--log`` (the run's ``lerobot_train`` output) gives each checkpoint's wall time since the run's
first log line, from LeRobot's "Checkpoint policy after step N" lines.
"""

from __future__ import annotations

import argparse
import csv
import os
import re
import time
from datetime import datetime
from pathlib import Path

IMAGE_KEY = "observation.images.image"
FIELDS = ("policy", "seed", "step", "train_wall_s", "lift", "place", "all", "n_per_task", "eval_s", "checkpoint")
_LOG_TIME = re.compile(r"INFO (\d{4}-\d\d-\d\d \d\d:\d\d:\d\d) ")
_CHECKPOINT = re.compile(r"INFO (\d{4}-\d\d-\d\d \d\d:\d\d:\d\d) \S+ Checkpoint policy after step (\d+)")


def checkpoint_times(log: Path) -> dict[int, float]:
    """{step: seconds from the log's first INFO line to that step's checkpoint}."""
    text = log.read_text(errors="replace")
    first = _LOG_TIME.search(text)
    if first is None:
        return {}

    def t(s):
        return datetime.strptime(s, "%Y-%m-%d %H:%M:%S").timestamp()

    t0 = t(first.group(1))
    return {int(m.group(2)): t(m.group(1)) - t0 for m in _CHECKPOINT.finditer(text)}


def checkpoints(run: Path) -> list[tuple[int, Path]]:
    """[(step, pretrained_model dir)] of a ``lerobot_train`` output dir, by step."""
    out = []
    for d in sorted((run / "checkpoints").glob("[0-9]*")):
        model = d / "pretrained_model"
        if (model / "model.safetensors").exists():
            out.append((int(d.name), model))
    return out


def read_rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def evaluate(
    run: Path,
    policy: str,
    seed: int,
    csv_path: Path,
    n_per_task: int,
    offset: int = 0,
    log: Path | None = None,
    steps: set[int] | None = None,
) -> list[dict]:
    from .policy import observation_of, success_rate

    done = {(r["policy"], int(r["seed"]), int(r["step"])) for r in read_rows(csv_path)}
    times = checkpoint_times(log) if log else {}
    new = []
    for step, model in checkpoints(run):
        total = offset + step
        if (policy, seed, total) in done or (steps and total not in steps):
            continue
        if observation_of(model) != policy:
            raise SystemExit(f"{model} was trained on the {observation_of(model)} observation, not {policy}")
        t = time.time()
        sr = success_rate(model, n_per_task=n_per_task, progress=False)
        row = {
            "policy": policy,
            "seed": seed,
            "step": total,
            "train_wall_s": round(times[step]) if step in times else "",
            "lift": sr["lift"],
            "place": sr["place"],
            "all": sr["all"],
            "n_per_task": n_per_task,
            "eval_s": round(time.time() - t),
            "checkpoint": os.path.relpath(model),
        }
        new_file = not csv_path.exists()
        csv_path.parent.mkdir(parents=True, exist_ok=True)
        with csv_path.open("a", newline="") as f:  # one row at a time: an interrupted eval keeps its rows
            w = csv.DictWriter(f, fieldnames=FIELDS)
            if new_file:
                w.writeheader()
            w.writerow(row)
        print(
            f"[image_only] {policy} seed {seed} step {total}: lift {sr['lift']:.0%} place {sr['place']:.0%}", flush=True
        )
        new.append(row)
    return new


def training_states_success(path: Path, n_per_task: int) -> dict:
    """Success on the training split's init states 0..n_per_task-1 (each in two demonstrations)."""
    from steermap_export.lerobot.evaluate import run_condition

    from .envs import N_TRAIN_INIT, DemoEnv, seed_of
    from .policy import load_policy, observation_of

    if not 0 < n_per_task <= N_TRAIN_INIT:
        raise SystemExit(f"--episodes must be in 1..{N_TRAIN_INIT} (the training init states)")
    policy, pre, post = load_policy(path)
    privileged = observation_of(path) == "privileged"
    out = {}
    for task in ("lift", "place"):
        runs = [(DemoEnv(task, privileged=privileged), seed_of(task, i)) for i in range(n_per_task)]
        eps = run_condition(policy, runs, preprocessor=pre, postprocessor=post, progress=False)
        for e, _ in runs:
            e.close()
        out[task] = sum(e.success for e in eps) / len(eps)
    out["all"] = (out["lift"] + out["place"]) / 2
    return out


def fixed_image_success(path: Path, n_per_task: int) -> dict:
    """Held-out success with every image replaced by a fixed frame (see the module docstring)."""
    import torch
    from lerobot.envs.utils import preprocess_observation

    from steermap_export.lerobot.evaluate import run_condition

    from .envs import DemoEnv, seed_of
    from .policy import held_out_runs, load_policy, observation_of

    policy, pre, post = load_policy(path)
    privileged = observation_of(path) == "privileged"
    out = {}
    for task in ("lift", "place"):
        env = DemoEnv(task, privileged=privileged)
        try:
            obs, _ = env.reset(seed=seed_of(task, 0))
        finally:
            env.close()
        frame = preprocess_observation(
            {"pixels": {"image": obs["pixels"]["image"][None]}, "agent_pos": obs["agent_pos"][None]}
        )[IMAGE_KEY]

        def fixed(o, frame=frame):
            o = dict(o)
            o[IMAGE_KEY] = frame.clone().to(dtype=o[IMAGE_KEY].dtype)
            return o

        runs = held_out_runs(n_per_task, tasks=(task,), privileged=privileged)
        with torch.inference_mode():
            eps = run_condition(
                policy, runs, preprocessor=pre, postprocessor=post, env_preprocessor=fixed, progress=False
            )
        for e, _ in runs:
            e.close()
        out[task] = sum(e.success for e in eps) / len(eps)
    out["all"] = (out["lift"] + out["place"]) / 2
    return out


def plot(csv_path: Path, png: Path, threshold: float = 0.8) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_rows(csv_path)
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), sharey=True)
    for ax, task in zip(axes, ("lift", "place")):
        for (policy, seed), style in zip(sorted({(r["policy"], r["seed"]) for r in rows}), ("o-", "s--", "^-.", "d:")):
            pts = sorted((int(r["step"]), float(r[task])) for r in rows if (r["policy"], r["seed"]) == (policy, seed))
            n = {r["n_per_task"] for r in rows if (r["policy"], r["seed"]) == (policy, seed)}
            ax.plot(
                *zip(*pts), style, label=f"{policy} (seed {seed}, {'/'.join(sorted(n))} held-out episodes per task)"
            )
        ax.axhline(threshold, color="grey", lw=0.8, ls=":")
        ax.set_title(f"{task}: held-out success")
        ax.set_xlabel("training step (batch 32)")
        ax.set_ylim(-0.03, 1.03)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("success rate")
    axes[0].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=120)
    plt.close(fig)
    return png


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("eval", help="evaluate a run's checkpoints into the CSV")
    e.add_argument("--run", required=True, help="a lerobot_train output dir (with checkpoints/)")
    e.add_argument("--policy", choices=("image-only", "privileged"), required=True)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--csv", required=True)
    e.add_argument("--episodes", type=int, default=20, help="held-out init states per task")
    e.add_argument("--offset", type=int, default=0, help="steps before this run (a finetune stage)")
    e.add_argument("--log", default=None, help="the run's lerobot_train log (wall time per checkpoint)")
    e.add_argument("--steps", default=None, help="only these total steps, comma-separated")
    fx = sub.add_parser("fixed-image", help="held-out success with one fixed image (does the policy look?)")
    fx.add_argument("--checkpoint", required=True)
    fx.add_argument("--csv", required=True)
    fx.add_argument("--episodes", type=int, default=20, help="held-out init states per task")
    tr = sub.add_parser("train-states", help="success on the training init states (generalisation gap)")
    tr.add_argument("--checkpoint", required=True)
    tr.add_argument("--csv", required=True)
    tr.add_argument("--episodes", type=int, default=20, help="training init states per task (0..N-1)")
    q = sub.add_parser("plot", help="draw the CSV's curves")
    q.add_argument("--csv", required=True)
    q.add_argument("--png", required=True)
    a = p.parse_args(argv)
    if a.cmd == "plot":
        print(plot(Path(a.csv), Path(a.png)))
        return 0
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(1)
    if a.cmd in ("fixed-image", "train-states"):
        from .policy import observation_of

        path, t = Path(a.checkpoint), time.time()
        if a.cmd == "fixed-image":
            sr, what = fixed_image_success(path, a.episodes), {"image": "fixed frame"}
        else:
            sr, what = training_states_success(path, a.episodes), {"init_states": f"training 0..{a.episodes - 1}"}
        row = {"checkpoint": os.path.relpath(path), "observation": observation_of(path), **what}
        row.update({k: sr[k] for k in ("lift", "place", "all")}, n_per_task=a.episodes, eval_s=round(time.time() - t))
        csv_path = Path(a.csv)
        new_file = not csv_path.exists()
        with csv_path.open("a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(row))
            if new_file:
                w.writeheader()
            w.writerow(row)
        print(f"[image_only] {path} ({a.cmd}): {sr}", flush=True)
        return 0
    steps = {int(s) for s in a.steps.split(",")} if a.steps else None
    evaluate(Path(a.run), a.policy, a.seed, Path(a.csv), a.episodes, a.offset, Path(a.log) if a.log else None, steps)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
