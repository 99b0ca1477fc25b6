"""Regenerate the demo policies: scripted demos -> stock ``lerobot-train`` (tiny SmolVLA, CPU) -> checkpoints.

    cd examples && python -m paper_demo.train --work outputs/paper_demo_train --seed 1 --finetune 400@5e-4
    cd examples && python -m paper_demo.train --work outputs/paper_demo_train --seed 2 --skip_demos --finetune 400@5e-4
    ... --resume      # after an interruption: go on from the last checkpoint (every --save_freq steps)

The recipe of the shipped seeds 1 and 2 (``checkpoints/seed<N>/training.json``): 3000 steps from
scratch at lr 1e-3 (``--steps 3000``, the default), then 400 steps at lr 5e-4 from that result
(``--finetune 400@5e-4``), batch 32; seed 0 ran the same two stages, its first stage on the
previous demonstrations (see its ``training.json``).

``--observation image-only`` trains the variant without privileged object positions (state =
the env's own 8-value proprioception, :class:`.envs.DemoEnv` ``privileged=False``) with a
trainable vision encoder of 8-pixel patches (16 image tokens instead of 4); it ships to
``checkpoints/image-only-seed<N>`` unless ``--ship`` says otherwise (``results/image-only.md``).

The three shipped policies share one set of demonstrations (``--demo_seed``, default 0) and
differ in the training seed (initialisation, batch order, flow noise).

Steps: (1) write the tiny SmolVLM description (:func:`steermap_export.lerobot.tiny.write_tiny_vlm_dir`);
(2) record scripted demonstrations on the training init states (:mod:`.training_data`); (3) run LeRobot's
own training entry point (``lerobot.scripts.lerobot_train``, the code behind ``lerobot-train``) on the
local dataset, on CPU, no hub, no wandb; (4) copy ``pretrained_model`` (safetensors + configs) and the
VLM description into ``--ship`` (default: this example's ``checkpoint/``) with a relative VLM path;
(5) measure the success rate on the held-out init states (:func:`.policy.success_rate`).

Training runs through :mod:`.fast_loading` (``lerobot_train`` with a bit-identical, faster frame
query; ``--stock_loader`` runs the unpatched entry point). Each stage keeps a checkpoint every
``--save_freq`` steps and a ``sessions.json`` (wall seconds per session), so ``--resume`` can
spread a long training over several sessions: LeRobot restores the weights, optimizer,
scheduler, RNG states and the sampler's position (``--resume=true --config_path=...``).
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
#: the image-only variant's vision patch size: the cube is ~3 pixels wide in the 64x64 image, so
#: 8x8 patches (16 image tokens after SmolVLM's 2x2 pixel shuffle) instead of the default 16
IMAGE_ONLY_PATCH = 8


def policy_args(vlm_dir: Path, freeze_vision_encoder: bool = True) -> list[str]:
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
        f"--policy.freeze_vision_encoder={str(freeze_vision_encoder).lower()}",
    ]


def train_args(
    dataset_root: Path,
    vlm_dir: Path,
    out: Path,
    steps: int,
    batch_size: int,
    seed: int,
    lr: float,
    init=None,
    save_freq: int | None = None,
    freeze_vision_encoder: bool = True,
) -> list[str]:
    arch = [f"--policy.path={init}"] if init else policy_args(vlm_dir, freeze_vision_encoder)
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
        f"--save_freq={save_freq or steps}",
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


def _last_step(out: Path) -> int:
    f = out / "checkpoints" / "last" / "training_state" / "training_step.json"
    return int(json.loads(f.read_text())["step"]) if f.exists() else 0


def _sessions(out: Path) -> list:
    f = out / "sessions.json"
    return json.loads(f.read_text()) if f.exists() else []


def run_stage(
    demos: Path,
    vlm: Path,
    out: Path,
    steps: int,
    batch_size: int,
    seed: int,
    lr: float,
    init: Path | None,
    save_freq: int,
    resume: bool,
    stock_loader: bool = False,
    freeze_vision_encoder: bool = True,
) -> dict:
    """One ``lerobot_train`` run into ``out`` (fresh, or resumed from ``out``'s last checkpoint);
    returns {steps, lr, init, seconds, sessions}. A finished stage is not rerun under ``resume``."""
    done = _last_step(out) if resume else 0
    if done > 0 and not (out / "sessions.json").exists():  # checkpoints written by another command
        note = "an earlier session not run by this script: its time is not known here"
        (out / "sessions.json").write_text(
            json.dumps([{"started": None, "seconds": None, "from_step": 0, "to_step": done, "note": note}], indent=2)
        )
    cwd = None
    if init is not None:  # run from inside a copy: a shipped config names the VLM as "vlm" (relative)
        cwd = out.parent / f"{out.name}-init"
        if not (resume and cwd.exists()):
            if cwd.exists():
                shutil.rmtree(cwd)
            shutil.copytree(init, cwd)
    if done >= steps:
        print(f"[train] {out.name}: already at step {done} of {steps}", flush=True)
    else:
        if done > 0:
            cfg = out / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
            args = ["--resume=true", f"--config_path={cfg}"]
            print(f"[train] {out.name}: resuming at step {done} of {steps}", flush=True)
        else:
            if out.exists():
                shutil.rmtree(out)
            args = train_args(demos, vlm, out, steps, batch_size, seed, lr, cwd, save_freq, freeze_vision_encoder)
        entry = "lerobot.scripts.lerobot_train" if stock_loader else "paper_demo.fast_loading"
        cmd = [sys.executable, "-m", entry, *args]
        print("[train] " + " ".join(cmd), flush=True)
        env = dict(
            os.environ,
            OMP_NUM_THREADS="1",
            HF_HUB_OFFLINE="1",
            HF_DATASETS_OFFLINE="1",
            PYTHONPATH=os.pathsep.join([str(HERE.parent), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep),
        )
        started, t = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()), time.time()
        subprocess.run(cmd, check=True, env=env, cwd=cwd)
        out.mkdir(parents=True, exist_ok=True)
        sessions = [
            *_sessions(out),
            {
                "started": started,
                "seconds": round(time.time() - t),
                "from_step": done,
                "to_step": _last_step(out),
                "loader": "stock" if stock_loader else "fast_loading",
            },
        ]
        (out / "sessions.json").write_text(json.dumps(sessions, indent=2))
    sessions = _sessions(out)
    known = [s["seconds"] for s in sessions]
    return {
        "steps": steps,
        "lr": lr,
        "init": str(init) if init is not None else None,
        # None when a session's time is not known (see its "note"): never a partial sum
        "seconds": None if None in known else sum(known),
        "sessions": sessions,
    }


def parse_finetune(text: str | None) -> tuple[int, float] | None:
    """``"400@5e-4"`` -> (400, 5e-4)."""
    if not text:
        return None
    steps, _, lr = text.partition("@")
    try:
        return int(steps), float(lr)
    except ValueError:
        raise SystemExit(f"--finetune wants STEPS@LR (e.g. 400@5e-4), got {text!r}") from None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--work", default="outputs/paper_demo_train")
    p.add_argument("--ship", default=None, help="default: checkpoints/seed<SEED> (image-only: image-only-seed<SEED>)")
    p.add_argument(
        "--observation",
        choices=("privileged", "image-only"),
        default="privileged",
        help="privileged: object positions in the state, frozen vision encoder (the shipped seeds);"
        " image-only: proprioception + camera, trainable vision encoder",
    )
    p.add_argument("--steps", type=int, default=3000)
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
    p.add_argument("--finetune", default=None, help="a second stage STEPS@LR from the first stage's result")
    p.add_argument("--save_freq", type=int, default=500, help="checkpoint every N steps (what --resume resumes)")
    p.add_argument("--resume", action="store_true", help="go on from each stage's last checkpoint in WORK")
    p.add_argument("--stock_loader", action="store_true", help="LeRobot's unpatched frame query (slower)")
    a = p.parse_args(argv)
    finetune = parse_finetune(a.finetune)
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    torch.set_num_threads(1)
    from steermap_export.lerobot.tiny import write_tiny_vlm_dir

    from .envs import is_privileged
    from .training_data import collect

    privileged = is_privileged(a.observation)
    work = Path(a.work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    vlm = (
        write_tiny_vlm_dir(work / "vlm")
        if privileged
        else write_tiny_vlm_dir(work / "vlm", patch_size=IMAGE_ONLY_PATCH)
    )
    demos = work / "demos"
    demo_json = work / "demos.json"
    t0 = time.time()
    if not a.skip_demos and not (a.resume and demo_json.exists()):
        if demos.exists():
            shutil.rmtree(demos)
        ds, ok = collect(demos, repeats=a.repeats, seed=a.demo_seed, privileged=privileged)
        print(
            f"[train] demos: {ds.num_episodes} episodes, {ds.num_frames} frames, scripted success {ok:.0%}"
            f" ({time.time() - t0:.0f} s)",
            flush=True,
        )
        demo_json.write_text(
            json.dumps(
                {
                    "episodes": ds.num_episodes,
                    "frames": ds.num_frames,
                    "scripted_success": ok,
                    "repeats": a.repeats,
                    "demo_seed": a.demo_seed,
                    "seconds": round(time.time() - t0),
                    **({} if privileged else {"observation": a.observation}),
                },
                indent=2,
            )
        )
    demo_info = json.loads(demo_json.read_text()) if demo_json.exists() else None
    out = work / f"run-seed{a.seed}"
    init = Path(a.init).resolve() if a.init else None
    freeze = privileged  # the image-only policy must learn to see
    stages = [
        run_stage(
            demos, vlm, out, a.steps, a.batch_size, a.seed, a.lr, init, a.save_freq, a.resume, a.stock_loader, freeze
        )
    ]
    if finetune:
        ft = work / f"run-seed{a.seed}-finetune"
        first = out / "checkpoints" / "last" / "pretrained_model"
        stages.append(
            run_stage(
                demos,
                vlm,
                ft,
                finetune[0],
                a.batch_size,
                a.seed,
                finetune[1],
                first,
                a.save_freq,
                a.resume,
                a.stock_loader,
                freeze,
            )
        )
        stages[-1]["init"] = "the first stage's result"
        out = ft
    train_s = None if any(s["seconds"] is None for s in stages) else sum(s["seconds"] for s in stages)
    pretrained = out / "checkpoints" / "last" / "pretrained_model"
    name = f"seed{a.seed}" if privileged else f"image-only-seed{a.seed}"
    dest = ship(pretrained, vlm, Path(a.ship) if a.ship else CHECKPOINTS / name)
    steps = sum(s["steps"] for s in stages)
    print(f"[train] lerobot-train: {steps} steps in {train_s} s; shipped to {dest}", flush=True)
    from .policy import success_rate

    sr = success_rate(dest, n_per_task=a.eval_episodes)
    info = {
        "steps": steps,
        "batch_size": a.batch_size,
        "lr": a.lr,
        "seed": a.seed,
        "init": str(a.init) if a.init else None,
        "from_scratch": a.init is None,
        "stages": stages,
        "train_seconds": train_s,
        "machine": f"{os.cpu_count()} CPU cores shared with other jobs, torch threads 1",
        "demos": demo_info,
        "demo_seed": a.demo_seed,
        "eval_init_states": f"the first {a.eval_episodes} held-out init states per task (40.., never in a demo)",
        "held_out_success": sr,
    }
    if not privileged:
        info["observation"] = a.observation
        info["vision"] = f"trainable SmolVLM vision encoder, patch {IMAGE_ONLY_PATCH}"
    (dest / "training.json").write_text(json.dumps(info, indent=2))
    print(f"[train] held-out success: {json.dumps(sr)}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
