"""``steermap-export record`` and ``steermap-export eval`` (LeRobot command-line style).

Options are dotted like LeRobot's (``--policy.path=...``, ``--env.type=...``,
``--eval.n_episodes=...``). The main CLI wires these in with :func:`register`;
``python -m steermap_export.lerobot.cli {record,eval} ...`` works standalone.

Examples::

    steermap-export record --policy.path=outputs/train/smolvla/checkpoints/last/pretrained_model \\
        --env.type=steermap_sim --env.task=lift,place --eval.n_episodes=20 \\
        --record.layers=-2 --dataset.root=outputs/rollouts/smolvla_lift

    steermap-export eval --policy.path=... --env.type=steermap_sim --env.task=lift \\
        --eval.n_episodes=20 --steer.artifact=speed-down.steer.safetensors --steer.alpha=0.5 \\
        --eval.prompts=slower,faster --output_dir=outputs/eval/speed_down

``--policy.path=tiny:smolvla`` builds the tiny random offline SmolVLA of
:mod:`steermap_export.lerobot.tiny` (smoke tests only).
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path

from .._util import argtype, parse_bool, parse_ints

_bool = argtype(parse_bool)
_ints = argtype(parse_ints)


def _add_common(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("policy")
    g.add_argument(
        "--policy.path",
        dest="policy_path",
        required=True,
        help="pretrained policy directory or hub id (tiny:smolvla for smoke tests)",
    )
    g.add_argument("--policy.device", dest="policy_device", default="cpu")
    g.add_argument("--policy.id", dest="policy_id", default=None, help="recorded as the policy id (default: the path)")
    g = p.add_argument_group("env")
    g.add_argument(
        "--env.type",
        dest="env_type",
        default="steermap_sim",
        help="any LeRobot env type (default: steermap_sim, the offline MuJoCo tabletop)",
    )
    g.add_argument("--env.task", dest="env_task", default=None, help="task(s); steermap_sim: reach,lift,place")
    g.add_argument("--env.episode_length", dest="env_episode_length", type=int, default=None)
    g.add_argument(
        "--env.discover_packages_path",
        dest="env_discover",
        default=None,
        help="import this package first (registers third-party LeRobot envs)",
    )
    g = p.add_argument_group("eval")
    g.add_argument("--eval.n_episodes", dest="n_episodes", type=int, default=10, help="episodes per task")
    g.add_argument(
        "--seed",
        dest="seed",
        type=int,
        default=0,
        help="first seed (steermap_sim: first fixed initial state of each task)",
    )
    g.add_argument("--max_steps", dest="max_steps", type=int, default=None)
    g.add_argument("--progress", dest="progress", type=_bool, default=True)
    g = p.add_argument_group("steer")
    g.add_argument("--steer.artifact", dest="steer_artifact", default=None)
    g.add_argument(
        "--steer.alpha",
        dest="steer_alpha",
        type=float,
        default=None,
        help="interpolation in [0, 1] (default: the artifact's)",
    )
    g.add_argument(
        "--steer.layer",
        dest="steer_layer",
        type=int,
        default=None,
        help="override the artifact's layer (negative counts from the end)",
    )
    g.add_argument(
        "--steer.backend",
        dest="steer_backend",
        default=None,
        help="apply implementation: native (the steermap wheel; the default when installed) or reference",
    )


def register(subparsers) -> None:
    """Add ``record`` and ``eval`` to an argparse subparsers object."""
    r = subparsers.add_parser(
        "record",
        help="record rollouts with action-expert activations as a LeRobotDataset",
        description="Run a policy in an env with capture on; write a LeRobotDataset (v3) "
        "whose frames carry the activations of the token that produced each action.",
    )
    _add_common(r)
    g = r.add_argument_group("record")
    g.add_argument(
        "--record.layers",
        dest="layers",
        type=_ints,
        default=[-2],
        help="expert layers to capture, comma-separated (default -2, the paper's)",
    )
    g.add_argument("--dataset.root", dest="dataset_root", required=True)
    g.add_argument("--dataset.repo_id", dest="repo_id", default="local/steermap_rollouts")
    g.add_argument("--dataset.video", dest="video", type=_bool, default=False, help="store images as mp4")
    g.add_argument(
        "--prompt", dest="prompt", default=None, help="append a prompt-steering sentence: faster, slower, higher, lower"
    )
    r.set_defaults(func=cmd_record)

    e = subparsers.add_parser(
        "eval",
        help="baseline vs steered / prompt-steered rollouts: SR, feature, p, plot",
        description="Run baseline and steered conditions on the same seeds; write "
        "stats.json, episodes.csv, gate_log.jsonl and a box plot PNG.",
    )
    _add_common(e)
    g = e.add_argument_group("eval output")
    g.add_argument(
        "--eval.feature",
        dest="feature",
        default=None,
        help="speed or z-displacement (default: the artifact's feature, else speed)",
    )
    g.add_argument(
        "--eval.prompts",
        dest="prompts",
        default="",
        help="prompt-steering conditions, comma-separated: faster,slower,higher,lower",
    )
    g.add_argument("--output_dir", dest="output_dir", required=True)
    e.set_defaults(func=cmd_eval)


# ------------------------------------------------------------------ loading


def load_policy(path: str, device: str = "cpu"):
    """(policy, preprocessor, postprocessor) from a pretrained directory / hub id, or a tiny policy."""
    if path.startswith("tiny:"):
        from . import tiny

        kind = path.split(":", 1)[1]
        if kind == "smolvla":
            import tempfile

            d = Path(tempfile.gettempdir()) / "steermap_tiny_vlm"
            return tiny.build_tiny_smolvla(d)
        raise SystemExit(f"unknown tiny policy {kind!r} (tiny:smolvla)")
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    cfg = PreTrainedConfig.from_pretrained(path)
    cfg.device = device
    cfg.pretrained_path = path
    policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg)
    policy.eval()
    pre, post = make_pre_post_processors(
        cfg, pretrained_path=path, preprocessor_overrides={"device_processor": {"device": device}}
    )
    return policy, pre, post


def make_runs(
    env_type: str, task: str | None, n_episodes: int, seed: int, episode_length: int | None, discover: str | None
):
    """[(vector env, seed)], the env config, and the envs to close."""
    if discover:
        importlib.import_module(discover)
    if env_type == "steermap_sim":
        importlib.import_module("steermap_export.sim")
    from lerobot.envs.factory import make_env_config

    kw = {}
    if task is not None:
        kw["task"] = task
    if episode_length is not None:
        kw["episode_length"] = episode_length
    cfg = make_env_config(env_type, **kw)
    envs = cfg.create_envs(n_envs=1)
    runs = []
    closers = []
    for _suite, by_task in envs.items():
        for task_id, venv in by_task.items():
            closers.append(venv)
            for i in range(n_episodes):
                if env_type == "steermap_sim":
                    from ..sim import N_INIT_STATES, init_state
                    from ..sim.lerobot_env import parse_tasks

                    name = parse_tasks(cfg.task)[task_id]
                    s = init_state(name, (seed + i) % N_INIT_STATES)
                else:
                    s = seed + i
                runs.append((venv, s))
    return runs, cfg, closers


def _env_processors(env_cfg, policy):
    try:
        from lerobot.envs.factory import make_env_pre_post_processors

        pre, post = make_env_pre_post_processors(env_cfg, getattr(policy, "config", None))
        return (pre if getattr(pre, "steps", None) else None), (post if getattr(post, "steps", None) else None)
    except Exception:  # noqa: BLE001 - envs without processors
        return None, None


def _steering(args, policy):
    if not args.steer_artifact:
        return None
    from .steering import load_steering

    return load_steering(
        policy, args.steer_artifact, alpha=args.steer_alpha, layer=args.steer_layer, backend=args.steer_backend
    )


# ------------------------------------------------------------------ commands


def cmd_record(args) -> int:
    from .evaluate import PROMPTS
    from .record import record

    policy, pre, post = load_policy(args.policy_path, args.policy_device)
    runs, env_cfg, closers = make_runs(
        args.env_type, args.env_task, args.n_episodes, args.seed, args.env_episode_length, args.env_discover
    )
    env_pre, env_post = _env_processors(env_cfg, policy)
    suffix = ""
    if args.prompt:
        if args.prompt not in PROMPTS:
            raise SystemExit(f"unknown prompt {args.prompt!r}; known: {sorted(PROMPTS)}")
        suffix = PROMPTS[args.prompt]
    try:
        ds, episodes = record(
            policy,
            runs,
            args.dataset_root,
            layers=args.layers,
            repo_id=args.repo_id,
            preprocessor=pre,
            postprocessor=post,
            env_preprocessor=env_pre,
            env_postprocessor=env_post,
            steering=_steering(args, policy),
            task_suffix=suffix,
            fps=env_cfg.fps,
            use_videos=args.video,
            policy_id=args.policy_id or args.policy_path,
            max_steps=args.max_steps,
            progress=args.progress,
        )
    finally:
        for v in closers:
            v.close()
    sr = sum(ep.success for ep in episodes) / max(1, len(episodes))
    print(
        json.dumps(
            {
                "dataset": str(args.dataset_root),
                "episodes": ds.num_episodes,
                "frames": ds.num_frames,
                "success_rate": sr,
            }
        )
    )
    return 0


def cmd_eval(args) -> int:
    from .evaluate import evaluate

    policy, pre, post = load_policy(args.policy_path, args.policy_device)
    steering = _steering(args, policy)
    feature = args.feature or (steering.manifest["feature"]["name"] if steering is not None else "speed")
    if feature not in ("speed", "z-displacement"):
        feature = "speed"
    prompts = [p for p in args.prompts.split(",") if p.strip()]
    runs, env_cfg, closers = make_runs(
        args.env_type, args.env_task, args.n_episodes, args.seed, args.env_episode_length, args.env_discover
    )
    env_pre, env_post = _env_processors(env_cfg, policy)
    try:
        res = evaluate(
            policy,
            runs,
            args.output_dir,
            feature=feature,
            steering=steering,
            prompts=prompts,
            preprocessor=pre,
            postprocessor=post,
            env_preprocessor=env_pre,
            env_postprocessor=env_post,
            max_steps=args.max_steps,
            progress=args.progress,
            extra={
                "policy": args.policy_id or args.policy_path,
                "env": args.env_type,
                "task": env_cfg.task,
                "artifact": args.steer_artifact,
            },
        )
    finally:
        for v in closers:
            v.close()
    for c in res["conditions"]:
        p = "-" if c["p_value"] is None else f"{c['p_value']:.3g}"
        print(
            f"{c['name']:>24}  SR {100 * c['success_rate']:5.1f}%  {feature} {c['feature_mean']:.4f} "
            f"(delta {c['delta_mean']:+.4f})  p {p}"
        )
    print(f"wrote {Path(args.output_dir) / 'stats.json'} and {res['plot']}")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="steermap-export", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    register(sub)
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
