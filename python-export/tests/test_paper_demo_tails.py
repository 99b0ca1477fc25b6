"""The redesigned scripted expert: its feature tails see the designed behaviour (no policy).

``examples/paper_demo/tail_check.py`` on fewer episodes (the committed full output is
``examples/paper_demo/results/tail-check.md``), plus the expert's own contract: vertical speed
independent of horizontal speed, and a lift task that does not end at a fixed height.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from helpers.skip_policy import require

os.environ.setdefault("MUJOCO_GL", "egl")
require("mujoco", "gymnasium")

from paper_demo import tail_check  # noqa: E402 - examples/ is on sys.path (conftest.py)
from steermap_export.sim.env import TabletopEnv, init_state  # noqa: E402


def test_tail_check_passes_on_one_repeat():
    res = tail_check.check(episodes=40, repeats=1)
    assert res["scripted_success"] == 1.0
    failed = {k: v for k, v in res["checks"].items() if not v["ok"]}
    assert not failed, failed
    z = res["z-displacement"]["phases"]
    # the high |dz| tail is not made of one phase (the old design: only descend/lift/lower)
    assert sum(d["high_tail"] > 0 for d in z.values()) >= 4


def test_tail_check_fails_when_vertical_speed_does_not_vary(monkeypatch):
    """The check can fail: with one vertical speed for every episode, the |dz| tails no longer
    come from faster or slower vertical motion within a phase."""
    from paper_demo import training_data

    monkeypatch.setattr(training_data, "VERTICAL_SPEED", (0.7, 0.7))
    res = tail_check.check(episodes=12, repeats=1)
    assert not res["checks"]["z_high_tail_faster_vertical_within_phase"]["ok"]


def test_vertical_speed_is_independent_of_horizontal_speed():
    e = TabletopEnv("place", obs_type="agent_pos")
    try:
        e.reset(seed=init_state("place", 0))
        a = e.expert_action(speed=1.0, vertical=0.3)
        assert e.expert_phase == "approach"
        assert abs(a[2]) == pytest.approx(0.3) and np.abs(a[:2]).max() > 0.3
        a = e.expert_action(speed=0.3, vertical=1.0)
        assert abs(a[2]) == pytest.approx(1.0) and np.abs(a[:2]).max() == pytest.approx(0.3)
    finally:
        e.close()


@pytest.mark.parametrize("v", [0.3, 1.0])
def test_lift_is_held_and_ends_at_a_behaviour_dependent_height(v):
    e = TabletopEnv("lift", obs_type="agent_pos")
    try:
        e.reset(seed=init_state("lift", 1))
        above = 0
        for _ in range(e._max_episode_steps):
            _, _, term, trunc, info = e.step(e.expert_action(speed=0.8, height=0.3, vertical=v))
            above = above + 1 if e.cube_pos[2] > e.LIFT_HEIGHT else 0
            if term or trunc:
                break
        assert term and info["is_success"] and above == e.LIFT_HOLD_STEPS
        # held for LIFT_HOLD_STEPS while still rising at v: the end height follows v
        expected = e.LIFT_HEIGHT + v * e.max_delta * e.LIFT_HOLD_STEPS
        assert e.cube_pos[2] == pytest.approx(expected, abs=0.02)
    finally:
        e.close()
