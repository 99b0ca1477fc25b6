"""Regenerate the demo policies: scripted demos -> stock ``lerobot-train`` (tiny SmolVLA, CPU) -> checkpoints.

    cd examples && python -m paper_demo.train --work outputs/paper_demo_train --seed 0   # -> checkpoints/seed0
    cd examples && python -m paper_demo.train --work outputs/paper_demo_train --seed 1 --skip_demos
    cd examples && python -m paper_demo.train --work outputs/paper_demo_train --seed 2 --skip_demos

The three shipped policies share one set of demonstrations (``--demo_seed``, default 0) and
differ in the training seed (initialisation, batch order, flow noise).

Steps: (1) write the tiny SmolVLM description (:func:`steermap_export.lerobot.tiny.write_tiny_vlm_dir`);
(2) record scripted demonstrations on the training init states (:mod:`.training_data`); (3) run LeRobot's
own training entry point (``lerobot.scripts.lerobot_train``, the code behind ``lerobot-train``) on the
local dataset, on CPU, no hub, no wandb; (4) copy ``pretrained_model`` (safetensors + configs) and the
VLM description into ``--ship`` (default: this example's ``checkpoint/``) with a relative VLM path;
(5) measure the success rate on the held-out init states (:func:`.policy.success_rate`).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
CHECKPOINTS = HERE / "checkpoints"


def policy_args(vlm_dir: Path) -> list[str]:
    """The tiny SmolVLA's architecture (a fresh policy; ``--init`` takes it from the checkpoint)."""
    return [
        "--policy.type=smolvla",
        f"--policy.vlm_model_name={vlm_dir}",
        "--policy.load_vlm_weights=false",
        "--policy.chunk_size=10",
        "--policy.n_action_steps=5",
        "--policy.num_steps=10",
        "--policy.resize_imgs_with_padding=[64,64]",
        "--policy.num_vlm_layers=4",
        "--policy.max_state_dim=16",
        "--policy.max_action_dim=8",
        "--policy.tokenizer_max_length=24",
        "--policy.train_expert_only=false",
        "--policy.freeze_vision_encoder=true",
    ]


def train_args(
    dataset_root: Path, vlm_dir: Path, out: Path, steps: int, batch_size: int, seed: int, lr: float, init=None
) -> list[str]:
    arch = [f"--policy.path={init}"] if init else policy_args(vlm_dir)
    return [
        "--dataset.repo_id=local/paper_demo_demos",
        f"--dataset.root={dataset_root}",
        "--dataset.video_backend=pyav",  # explicit: the default probes torchcodec (loading tracebacks)
        *arch,
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        f"--policy.optimizer_lr={lr}",
        "--policy.scheduler_warmup_steps=100",
        f"--policy.scheduler_decay_steps={steps}",
        f"--policy.scheduler_decay_lr={lr / 20}",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        f"--seed={seed}",
        "--num_workers=0",
        "--wandb.enable=false",
        f"--save_freq={steps}",
        "--log_freq=100",
        f"--output_dir={out}",
        "--job_name=paper_demo",
    ]


def ship(pretrained: Path, vlm_dir: Path, dest: Path) -> Path:
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    for f in pretrained.iterdir():
        if f.is_file() and f.name != "train_config.json":
            shutil.copy2(f, dest / f.name)
    shutil.copytree(vlm_dir, dest / "vlm")
    cfg = json.loads((dest / "config.json").read_text())
    cfg["vlm_model_name"] = "vlm"  # resolved against the checkpoint directory by policy.load_policy
    (dest / "config.json").write_text(json.dumps(cfg, indent=4))
    pre = dest / "policy_preprocessor.json"
    if pre.exists():  # the tokenizer step names the VLM directory too; policy.load_policy overrides it
        pj = json.loads(pre.read_text())
        for step in pj.get("steps", []):
            if "tokenizer_name" in step.get("config", {}):
                step["config"]["tokenizer_name"] = "vlm"
        pre.write_text(json.dumps(pj, indent=2))
    return dest


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--work", default="outputs/paper_demo_train")
    p.add_argument("--ship", default=None, help="default: checkpoints/seed<SEED>")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--batch_size", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0, help="training seed")
    p.add_argument("--demo_seed", type=int, default=0, help="seed of the demonstrations' speeds and heights")
    p.add_argument("--repeats", type=int, default=2, help="demos per training init state and task")
    p.add_argument("--eval_episodes", type=int, default=10, help="held-out init states per task")
    p.add_argument("--skip_demos", action="store_true", help="reuse WORK/demos (recorded by an earlier run)")
    p.add_argument(
        "--init",
        default=None,
        help="fine-tune this checkpoint (a directory written by this script) instead of training from scratch",
    )
    a = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(1)
    from steermap_export.lerobot.tiny import write_tiny_vlm_dir

    from .training_data import collect

    work = Path(a.work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    vlm = write_tiny_vlm_dir(work / "vlm")
    demos = work / "demos"
    t0 = time.time()
    demo_info = None
    if not a.skip_demos:
        if demos.exists():
            shutil.rmtree(demos)
        ds, ok = collect(demos, repeats=a.repeats, seed=a.demo_seed)
        print(
            f"[train] demos: {ds.num_episodes} episodes, {ds.num_frames} frames, scripted success {ok:.0%}"
            f" ({time.time() - t0:.0f} s)",
            flush=True,
        )
        demo_info = {
            "episodes": ds.num_episodes,
            "frames": ds.num_frames,
            "scripted_success": ok,
            "repeats": a.repeats,
            "demo_seed": a.demo_seed,
            "seconds": round(time.time() - t0),
        }
    out = work / f"run-seed{a.seed}"
    if out.exists():
        shutil.rmtree(out)
    t1 = time.time()
    init = cwd = None
    if a.init:  # a copy, run from inside it: its config and tokenizer name the VLM as "vlm" (relative)
        init = work / f"init-seed{a.seed}"
        if init.exists():
            shutil.rmtree(init)
        shutil.copytree(Path(a.init).resolve(), init)
        cwd = init
    cmd = [
        sys.executable,
        "-m",
        "lerobot.scripts.lerobot_train",
        *train_args(demos, vlm, out, a.steps, a.batch_size, a.seed, a.lr, init),
    ]
    print("[train] " + " ".join(cmd), flush=True)
    env = dict(os.environ, OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1")
    subprocess.run(cmd, check=True, env=env, cwd=cwd)
    train_s = time.time() - t1
    pretrained = out / "checkpoints" / "last" / "pretrained_model"
    dest = ship(pretrained, vlm, Path(a.ship) if a.ship else CHECKPOINTS / f"seed{a.seed}")
    print(f"[train] lerobot-train: {a.steps} steps in {train_s:.0f} s; shipped to {dest}", flush=True)
    from .policy import success_rate

    sr = success_rate(dest, n_per_task=a.eval_episodes)
    info = {
        "steps": a.steps,
        "batch_size": a.batch_size,
        "lr": a.lr,
        "seed": a.seed,
        "init": str(a.init) if a.init else None,
        "train_seconds": round(train_s),
        "demos": demo_info,
        "demo_seed": a.demo_seed,
        "eval_init_states": f"the first {a.eval_episodes} held-out init states per task (40.., never in a demo)",
        "held_out_success": sr,
    }
    (dest / "training.json").write_text(json.dumps(info, indent=2))
    print(f"[train] held-out success: {json.dumps(sr)}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
