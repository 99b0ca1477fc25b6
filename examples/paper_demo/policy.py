"""Loading the shipped demo policy (offline) and running it on held-out init states."""

from __future__ import annotations

import json
from pathlib import Path

from .envs import HELD_OUT, OBSERVATIONS, TASKS, DemoEnv, seed_of

CHECKPOINTS = Path(__file__).resolve().parent / "checkpoints"
#: the shipped policies, one per training seed (:mod:`.train` regenerates them); the full run
#: uses seeds 0, 1 and 2 and tells how to train a missing one
SEEDS = (0, 1, 2)
CHECKPOINT = CHECKPOINTS / "seed0"


def checkpoint_of(seed: int, root: Path | None = None) -> Path:
    return Path(root or CHECKPOINTS) / f"seed{seed}"


def observation_of(path: str | Path) -> str:
    """The checkpoint's observation mode (``"privileged"`` or ``"image-only"``), from the state
    size in its ``config.json``."""
    cfg = json.loads((Path(path) / "config.json").read_text())
    dim = cfg["input_features"]["observation.state"]["shape"][0]
    for name, d in OBSERVATIONS.items():
        if d == dim:
            return name
    raise ValueError(f"{path}: state of {dim} values is neither observation {OBSERVATIONS}")


def load_policy(path: str | Path = CHECKPOINT):
    """(policy, preprocessor, postprocessor) of a checkpoint written by :mod:`.train`.

    ``vlm_model_name`` (and the tokenizer's name) are stored relative to the checkpoint.
    """
    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    path = Path(path).resolve()
    cfg = PreTrainedConfig.from_pretrained(path)
    vlm = Path(cfg.vlm_model_name)
    if not vlm.is_absolute():
        cfg.vlm_model_name = str(path / vlm)
    cfg.device = "cpu"
    cfg.pretrained_path = str(path)
    torch.manual_seed(0)
    policy = SmolVLAPolicy.from_pretrained(path, config=cfg)
    policy.eval()
    pre, post = make_pre_post_processors(
        cfg,
        pretrained_path=str(path),
        preprocessor_overrides={
            "device_processor": {"device": "cpu"},
            "tokenizer_processor": {"tokenizer_name": cfg.vlm_model_name},
        },
    )
    return policy, pre, post


def held_out_runs(n_per_task: int = len(HELD_OUT), tasks=TASKS, first: int = 0, privileged: bool = True):
    """[(env, seed)] over the held-out init states (:data:`.envs.HELD_OUT`), task by task."""
    return [
        (DemoEnv(t, privileged=privileged), seed_of(t, HELD_OUT[(first + i) % len(HELD_OUT)]))
        for t in tasks
        for i in range(n_per_task)
    ]


def success_rate(path=CHECKPOINT, n_per_task: int = len(HELD_OUT), progress: bool = True) -> dict:
    from steermap_export.lerobot.evaluate import run_condition

    policy, pre, post = load_policy(path)
    privileged = observation_of(path) == "privileged"  # the observation the checkpoint was trained on
    out = {}
    for t in TASKS:
        runs = held_out_runs(n_per_task, tasks=(t,), privileged=privileged)
        eps = run_condition(policy, runs, preprocessor=pre, postprocessor=post, progress=progress, desc=f"eval {t}")
        for env, _ in runs:
            env.close()
        out[t] = sum(e.success for e in eps) / len(eps)
    out["all"] = sum(out[t] for t in TASKS) / len(TASKS)
    return out


if __name__ == "__main__":
    print(json.dumps(success_rate(), indent=2))
