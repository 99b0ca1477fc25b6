"""The paper demo's run is resumable: a run stopped part-way (and left with a cut CSV line, as a
kill would) and then resumed writes the same ``episodes.csv``, table and agreement as one
uninterrupted run, without re-recording or refitting what the first session finished.

A tiny configuration: one policy seed, 2 fitting rollouts and 1 held-out init state per task,
the mean-difference row only, Setting 2, the prompt rows.

A run can also be resumed with rows added (as the VLM baseline was added to a run in progress):
the old rows' episodes and artifacts are kept, only the new rows run, and the result has the
same episodes as a run started with every row.
"""

from __future__ import annotations

import json
import os
import shutil

import pytest

from helpers.skip_policy import require

os.environ.setdefault("MUJOCO_GL", "egl")
require("torch", "lerobot", "mujoco", "matplotlib")

from paper_demo import conditions, pipeline, stages  # noqa: E402 - examples/ is on sys.path
from paper_demo.policy import SEEDS  # noqa: E402

CONFIG = {
    "seeds": (SEEDS[0],),
    "n_fit": 2,
    "n_eval": 1,
    "rows": ["mean-difference"],
    "settings": (2,),
    "prompts": True,
    "quick": True,
    "max_tail": conditions.QUICK_MAX_TAIL_SAMPLES,
    "dimas_solver": conditions.EXACT_SOLVER,
}
#: 2 baseline + 2 features x 2 directions x 2 steered + 4 prompts x 2
N_EPISODES = 2 + 8 + 8
STOP_AFTER = 5  # baseline (2), speed decrease (2), then one episode into speed increase


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    if stages.steermap_cli() is None:
        pytest.fail("the steermap CLI is not built (scripts/setup.sh or cargo build --release)")
    root = tmp_path_factory.mktemp("resume")
    full = pipeline.run(root / "full", **CONFIG)
    part = pipeline.run(root / "part", **CONFIG, max_episodes=STOP_AFTER)
    csv_path = root / "part" / "episodes.csv"
    after_first = csv_path.read_text()
    arts = {p.name: p.stat().st_mtime_ns for p in (root / "part" / "seed0" / "artifacts").iterdir()}
    csv_path.write_text(after_first[: len(after_first) - 20])  # a kill in the middle of the last line
    resumed = pipeline.run(root / "part", **CONFIG, resume=True)
    return root, full, part, after_first, arts, resumed


def test_a_session_stops_after_max_episodes(runs):
    root, _, part, after_first, _, _ = runs
    assert part["complete"] is False
    assert len(after_first.splitlines()) == 1 + STOP_AFTER
    assert part["sessions"][-1]["new_episodes"] == STOP_AFTER


def test_the_resumed_run_equals_the_uninterrupted_one(runs):
    root, full, _, _, _, resumed = runs
    assert resumed["complete"] is True
    a, b = (root / "full" / "episodes.csv").read_text(), (root / "part" / "episodes.csv").read_text()
    assert len(a.splitlines()) == 1 + N_EPISODES
    assert b == a  # same episodes, same order: the resumed session ran exactly the missing ones
    assert (root / "part" / "table.json").read_text() == (root / "full" / "table.json").read_text()
    assert resumed["seeds"]["0"]["agreement"] == full["seeds"]["0"]["agreement"]
    assert all(x["calls"] > 0 and x["agree"] for x in resumed["seeds"]["0"]["agreement"].values())
    # the cut line's episode and the rest: N - STOP_AFTER + 1 new episodes in the second session
    assert [s["new_episodes"] for s in resumed["sessions"]] == [STOP_AFTER, N_EPISODES - STOP_AFTER + 1]


def test_resume_reuses_rollouts_and_artifacts(runs):
    root, _, _, _, arts, _ = runs
    now = {p.name: p.stat().st_mtime_ns for p in (root / "part" / "seed0" / "artifacts").iterdir()}
    assert now == arts  # not refitted
    prog = json.loads((root / "part" / "seed0" / "progress.json").read_text())
    assert prog["fit"]["fit_episodes"] == 2 * CONFIG["n_fit"]
    assert sorted(map(tuple, prog["fitted"])) == sorted(
        (2, f, d) for f in conditions.FEATURES for d in conditions.DIRECTIONS
    )


def test_resume_refuses_another_configuration(runs):
    root = runs[0]
    with pytest.raises(SystemExit, match="another configuration"):
        pipeline.run(root / "part", **{**CONFIG, "n_eval": 2}, resume=True)


#: the run above, resumed with the VLM row added
GROWN = {**CONFIG, "rows": ["mean-difference", "vlm-mean-difference"]}
N_NEW = 2 * 2 * 2  # 2 features x 2 directions x 2 held-out runs of the added row


@pytest.fixture(scope="module")
def grown(runs):
    root = runs[0]
    shutil.copytree(root / "full", root / "grow")
    sdir = root / "grow" / "seed0"
    arts = {p.name: p.stat().st_mtime_ns for p in (sdir / "artifacts").iterdir()}
    rollouts = {str(p): p.stat().st_mtime_ns for p in (sdir / "rollouts").rglob("*") if p.is_file()}
    resumed = pipeline.run(root / "grow", **GROWN, resume=True)
    fresh = pipeline.run(root / "both", **GROWN)
    return root, arts, rollouts, resumed, fresh


def test_a_run_resumed_with_a_row_added_runs_only_that_row(grown):
    root, arts, rollouts, resumed, _ = grown
    sdir = root / "grow" / "seed0"
    assert json.loads((root / "grow" / "run-config.json").read_text())["rows"] == GROWN["rows"]
    old = (root / "full" / "episodes.csv").read_text()
    new = (root / "grow" / "episodes.csv").read_text()
    assert new.startswith(old)  # the old episodes are kept as they were
    assert resumed["sessions"][-1]["new_episodes"] == N_NEW
    assert {line.split(",")[4] for line in new[len(old) :].splitlines()} == {"vlm-mean-difference"}
    now = {p.name: p.stat().st_mtime_ns for p in (sdir / "artifacts").iterdir()}
    assert {k: now[k] for k in arts} == arts  # the old rows' artifacts are not refitted
    assert len(set(now) - set(arts)) == 2 * 2 * 4  # the new row: one artifact per VLM layer
    assert {str(p): p.stat().st_mtime_ns for p in (sdir / "rollouts").rglob("*") if p.is_file()} == rollouts
    assert json.loads((sdir / "progress.json").read_text())["vlm_fit"]["vlm_layers"] == 4


def test_the_grown_run_has_the_episodes_of_a_run_with_every_row(grown):
    root, _, _, resumed, fresh = grown
    a = (root / "grow" / "episodes.csv").read_text().splitlines()
    b = (root / "both" / "episodes.csv").read_text().splitlines()
    assert a[0] == b[0] and sorted(a[1:]) == sorted(b[1:])  # the same episodes, in another order
    assert (root / "grow" / "table.json").read_text() == (root / "both" / "table.json").read_text()
    assert resumed["seeds"]["0"]["agreement"] == fresh["seeds"]["0"]["agreement"]


def test_resume_refuses_rows_removed_or_replaced(grown):
    root = grown[0]
    for rows in (["mean-difference"], ["regression", "vlm-mean-difference"]):
        with pytest.raises(SystemExit, match="another configuration"):
            pipeline.run(root / "grow", **{**CONFIG, "rows": rows}, resume=True)
    with pytest.raises(SystemExit, match="another configuration"):  # a row added and something else changed
        pipeline.run(root / "grow", **{**GROWN, "rows": [*GROWN["rows"], "regression"], "n_eval": 2}, resume=True)
