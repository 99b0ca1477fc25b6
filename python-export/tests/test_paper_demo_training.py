"""Training the demo policy: the fast frame query is bit-identical, and ``--resume`` gives the
same weights as an uninterrupted run.

A 4-demo dataset, a few ``lerobot_train`` steps each way (batch 4), compared byte for byte:

* :func:`paper_demo.fast_loading.check_identical` (stock vs fast, every value of every frame) and the
  weights after training with the stock entry point vs :mod:`paper_demo.fast_loading`;
* an uninterrupted run vs one killed after its first checkpoint and resumed with
  :func:`paper_demo.train.run_stage` (``resume=True``): LeRobot restores weights, optimizer,
  scheduler, RNG states and the sampler position, and :func:`paper_demo.fast_loading.cycle_keeping_rng`
  keeps the data iterator's creation from shifting the restored RNG stream, so the result is the
  same bytes.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import time

import pytest

from helpers.skip_policy import require

os.environ.setdefault("MUJOCO_GL", "egl")
torch = require("torch", "lerobot", "mujoco")

from paper_demo import fast_loading, train  # noqa: E402 - examples/ is on sys.path (conftest.py)

STEPS, SAVE, BATCH = 8, 2, 4


def weights(out) -> str:
    """SHA-256 of the last checkpoint's weights (pytest would diff the raw bytes for minutes)."""
    return hashlib.sha256(
        (out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").read_bytes()
    ).hexdigest()


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    from paper_demo.training_data import collect
    from steermap_export.lerobot.tiny import write_tiny_vlm_dir

    root = tmp_path_factory.mktemp("train")
    collect(root / "demos", episodes=2, repeats=1, progress=False)
    return root, root / "demos", write_tiny_vlm_dir(root / "vlm")


def stage(demos, name, stock=False, resume=False):
    root, ds, vlm = demos
    out = root / name
    train.run_stage(ds, vlm, out, STEPS, BATCH, 3, 1e-3, None, SAVE, resume, stock_loader=stock)
    return out


def test_fast_query_returns_the_stock_values(demos):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    _, ds, _ = demos
    dt = {"action": [i / 20 for i in range(10)], "observation.images.image": [0], "observation.state": [0]}
    d = LeRobotDataset("local/paper_demo_demos", root=ds, delta_timestamps=dt, video_backend="pyav")
    assert fast_loading.check_identical(d, range(len(d))) >= 10 * len(d)  # every value of every item


def test_fast_loading_trains_the_same_weights_as_stock(demos):
    fast, stock = stage(demos, "fast"), stage(demos, "stock", stock=True)
    assert train._last_step(fast) == train._last_step(stock) == STEPS
    assert weights(fast) == weights(stock), "the fast frame query changed the training"
    assert [s["loader"] for s in train._sessions(stock)] == ["stock"]


def test_resume_gives_the_uninterrupted_weights(demos):
    root, ds, vlm = demos
    full = root / "fast"
    if not (full / "checkpoints").exists():
        full = stage(demos, "fast")
    out = root / "resumed"
    args = train.train_args(ds, vlm, out, STEPS, BATCH, 3, 1e-3, None, SAVE)
    env = dict(os.environ, OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1")
    env["PYTHONPATH"] = os.pathsep.join([str(train.HERE.parent), env.get("PYTHONPATH", "")])
    proc = subprocess.Popen([sys.executable, "-m", "paper_demo.fast_loading", *args], env=env)
    try:  # interrupt it as soon as its first checkpoint is complete
        deadline = time.time() + 600
        while train._last_step(out) == 0 and proc.poll() is None and time.time() < deadline:
            time.sleep(0.02)
    finally:
        proc.kill()
        proc.wait()
    stopped = train._last_step(out)
    assert 0 < stopped < STEPS, f"the run was not interrupted mid-way (last checkpoint at step {stopped})"
    train.run_stage(ds, vlm, out, STEPS, BATCH, 3, 1e-3, None, SAVE, resume=True)
    assert train._last_step(out) == STEPS
    assert train._sessions(out)[-1]["from_step"] == stopped
    assert weights(out) == weights(full), "the resumed run's weights differ from the uninterrupted run's"
