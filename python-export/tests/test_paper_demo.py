"""The paper demo's pipeline on one shipped policy and few episodes: every stage, every row.

Checks the recorded LeRobotDataset, every row's artifacts (reference reader, Rust CLI
``validate --deep``, wasm in Node, the controls' construction), native-vs-reference agreement
on every steered call, the per-episode CSV and that :mod:`paper_demo.stats` recomputes the
table from it, and the report.
"""

from __future__ import annotations

import csv
import json
import math
import os

import numpy as np
import pytest

from helpers.skip_policy import require

os.environ.setdefault("MUJOCO_GL", "egl")
torch = require("torch", "lerobot", "mujoco", "matplotlib")

from paper_demo import conditions, pipeline, report, stages, stats  # noqa: E402 - examples/ is on sys.path
from paper_demo.policy import CHECKPOINTS, SEEDS  # noqa: E402

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
N_FIT, N_EVAL = 4, 1


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    if stages.steermap_cli() is None:
        pytest.fail("the steermap CLI is not built (scripts/setup.sh or cargo build --release)")
    out = tmp_path_factory.mktemp("paper_demo") / "out"
    res = pipeline.run(
        out,
        seeds=(SEEDS[0],),
        n_fit=N_FIT,
        n_eval=N_EVAL,
        settings=(2, 3),
        quick=True,
        max_tail=conditions.QUICK_MAX_TAIL_SAMPLES,
        # POT's low-rank solver at the paper's parameters costs minutes per fit on a CPU: the
        # pipeline's plumbing is tested with exact OT as the primary row's solver
        dimas_solver=conditions.EXACT_SOLVER,
    )
    return out, res


@pytest.mark.parametrize("seed", SEEDS)
def test_shipped_checkpoints_are_small_and_complete(seed):
    ck = CHECKPOINTS / f"seed{seed}"
    files = {p.name for p in ck.iterdir()}
    assert {"config.json", "model.safetensors", "policy_preprocessor.json", "training.json"} <= files
    assert (ck / "vlm" / "tokenizer.json").exists()
    assert sum(p.stat().st_size for p in ck.rglob("*") if p.is_file()) < 8 * 2**20
    assert json.loads((ck / "training.json").read_text())["seed"] == seed


def test_rollouts_are_a_lerobot_dataset(run):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out, res = run
    ds = LeRobotDataset("local/steermap_rollouts", root=out / "seed0" / "rollouts", video_backend="pyav")
    assert ds.num_episodes == res["seeds"]["0"]["fit_episodes"] == 2 * N_FIT
    assert "steermap.activations.layer_" in " ".join(ds.features)


def test_every_row_fits_and_validates_natively_and_in_wasm(run):
    from steermap_export.reference import read_file

    out, res = run
    s = res["seeds"]["0"]
    arts = sorted((out / "seed0" / "artifacts").glob("*.steer.safetensors"))
    # every row x feature x direction in Setting 2 (a VLM row: one per VLM layer), DiMaS x feature
    # x direction in Setting 3
    n_vlm = s["vlm_capture"]["vlm_layers"]
    assert n_vlm == 4  # the tiny demo VLM's every layer
    n_fm = len(conditions.ROWS) - len(conditions.VLM_ROWS)
    assert len(arts) == n_fm * 4 + len(conditions.VLM_ROWS) * 4 * n_vlm + 4
    for p in arts:
        man = read_file(p).manifest
        assert s["validate_native"][p.name]["ok"], s["validate_native"][p.name]
        assert s["validate_wasm"][p.name]["ok"], s["validate_wasm"][p.name]
        control = man["provenance"].get("control", {}).get("kind")
        row = p.name.split("-", 2)[-1] if p.name.startswith("speed-") else p.name[len("z-displacement-") :]
        if row.startswith("dimas-") and not row.startswith(("dimas-exact", "dimas-shuffled")):  # the primary row
            assert man["provenance"]["solver"]["name"] == res["dimas_solver"] == conditions.EXACT_SOLVER
        if row.startswith("dimas-exact"):
            assert man["provenance"]["solver"]["name"] == conditions.EXACT_SOLVER
        if row.startswith("target-mean"):
            assert control == "target-mean" and man["map"]["plan"] == "none"
        if row.startswith("random-direction"):
            assert control == "random-direction" and man["method"] == "mean-difference"
        if row.startswith(("mean-difference", "regression", "random-direction")):
            assert man["alpha"] == conditions.BASELINE_ALPHA
        if ".vlm" in p.name:
            vlm_row = next(r for r in conditions.VLM_ROWS if f"-{r}-" in p.name)
            assert man["method"] == ("regression" if vlm_row == "vlm-regression" else "mean-difference")
            if vlm_row == "vlm-regression":  # the ridge probe on the token mean, shift from the tail quantile
                assert {"steps.0.regression.weight", "steps.0.regression.bias"} <= set(read_file(p).tensors)
            if "vlm-random-direction" in p.name:
                # the null of the layer's mean-difference: its gate, its shift's norm, another direction
                assert control == "random-direction"
                md = read_file(p.parent / p.name.replace("vlm-random-direction", "vlm-mean-difference"))
                null = read_file(p)
                for k in ("steps.0.gate.weight", "steps.0.gate.bias", "steps.0.gate.platt"):
                    assert np.array_equal(null.tensors[k], md.tensors[k]), k
                a, b = (np.asarray(x.tensors["steps.0.shift"], np.float64) for x in (null, md))
                assert np.linalg.norm(a) == pytest.approx(np.linalg.norm(b), rel=1e-6)
                assert abs(a @ b) < 0.5 * np.linalg.norm(a) * np.linalg.norm(b)
            assert man["target"]["hook"].endswith(f"text_model.layers.{p.name.split('.vlm')[1].split('.')[0]}")
            assert man["target"]["num_steps"] == 1 and man["gate"]["aggregation"] == "token-mean"
            assert man["alpha"] == conditions.BASELINE_ALPHA


def test_native_runtime_agrees_with_reference_on_every_steered_call(run):
    _, res = run
    ag = res["seeds"]["0"]["agreement"]
    assert len(ag) == len(conditions.ROWS) * 4 + 4
    assert sum(a["calls_with_steering"] for a in ag.values()) > 0
    for name, a in ag.items():
        assert a["calls"] > 0 and a["agree"], (name, a)


def test_csv_has_every_episode_and_stats_recomputes_the_table(run):
    out, res = run
    rows = stats.read_csv(out / "episodes.csv")
    n_pairs = 2 * N_EVAL
    steered = len(conditions.ROWS) * 4 * n_pairs + 4 * N_EVAL  # Setting 3 runs on place only
    prompts = len(conditions.PROMPTS) * n_pairs
    assert len(rows) == n_pairs + steered + prompts
    with open(out / "episodes.csv") as f:
        assert tuple(next(csv.reader(f))) == stats.COLUMNS
    tab, cons = stats.table(rows), stats.contrasts(rows)
    # the committed table is the CSV's: the same JSON text, the same markdown
    committed = json.loads((out / "table.json").read_text())
    assert json.dumps(committed["rows"]) == json.dumps(tab)
    assert json.dumps(committed["contrasts"]) == json.dumps(cons)
    assert (out / "table.md").read_text() == stats.markdown(tab, stats.baseline_summary(rows), cons)
    # every method beside its null, and every steered row's two directions, in each cell
    kinds = {(c["row"], c["other_kind"]) for c in cons}
    assert {("dimas", "null"), ("mean-difference", "null"), ("vlm-mean-difference", "null")} <= kinds
    assert ("dimas", "control") in kinds and ("dimas", "direction") in kinds
    assert all(c["p_holm"] >= c["p"] for c in cons if not math.isnan(c["p"]))
    # Holm over every test: 1 speed metric, 2 z metrics per row
    per_dir = (len(conditions.ROWS) + 1) * (1 + 2)
    assert len(tab) == 2 * per_dir + 2 * (1 + 2)
    for r in tab:
        assert r["p_holm"] >= r["p"] or math.isnan(r["p"])
        if r["kind"] not in ("prompt",):
            assert r["mean_dh"] >= 0 and math.isfinite(r["mean_dh"]), r
    # a steered row moves the residual; the same gate and alpha move it less toward one point
    vlm = [r for r in tab if r["row"] == "vlm-mean-difference"]
    assert len(vlm) == 2 * 3 and all(0 <= r["gate_fire_rate"] <= 1 for r in vlm)
    assert len([r for r in tab if r["row"] == "vlm-random-direction"]) == 2 * 3
    assert len([r for r in tab if r["row"] == "vlm-regression"]) == 2 * 3
    md = {(r["feature"], r["direction"]): r["mean_dh"] for r in tab if r["row"] == "mean-difference"}
    rd = {(r["feature"], r["direction"]): r["mean_dh"] for r in tab if r["row"] == "random-direction"}
    for k in md:
        if md[k] > 0:  # same norm, same gate: the random direction's ||dh|| equals mean-difference's
            assert rd[k] == pytest.approx(md[k], rel=0.5)


def test_report_and_plot(run):
    out, res = run
    rep = (out / "report.md").read_text()
    assert "Differences from the paper" in rep and "Holm" in rep and "QUICK run" in rep
    assert (out / "changes.png").read_bytes()[:8] == PNG_MAGIC
    for r in conditions.ROWS:
        assert f"`{r.name}`" in rep


def test_holm_matches_a_worked_example():
    # p = (0.01, 0.04, 0.03, 0.005), m = 4: sorted 0.005*4, 0.01*3, 0.03*2, 0.04*1 -> monotone
    assert stats.holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    assert stats.holm([0.5, 0.9]) == pytest.approx([1.0, 1.0])  # monotone: never below a smaller p's
    assert stats.holm([0.001, 0.02, 0.5]) == pytest.approx([0.003, 0.04, 0.5])


def test_stats_pairs_by_seed_task_and_init_state():
    base = dict(feature="", direction="", kind="", alpha=0.0, setting=2, gate_fire_rate=float("nan"))
    rows = []
    for i in range(6):
        b = dict(
            base,
            policy_seed=0,
            row="baseline",
            task="lift",
            init_state=40 + i,
            success=True,
            frames=40.0,
            speed=1.0 + 0.1 * i,
            z_sum=5.0,
            z_per_frame=0.1,
            mean_dh=float("nan"),
            mean_h=float("nan"),
        )
        s = dict(
            b,
            row="dimas",
            kind="paper",
            feature="speed",
            direction="decrease",
            alpha=0.5,
            speed=b["speed"] * 0.9,
            mean_dh=1.0,
            mean_h=10.0,
        )
        rows += [b, s]
    tab = stats.table(rows)
    assert len(tab) == 1 and tab[0]["n_pairs"] == 6
    assert tab[0]["delta_pct"] == pytest.approx(-10.0) and tab[0]["intended_and_significant"]
    assert np.isclose(tab[0]["delta_pct_per_unit_dh"], -10.0)


def _episode(row, direction, init_state, speed, kind="paper", seed=0):
    return dict(
        policy_seed=seed,
        setting=2,
        feature="" if row == "baseline" else "speed",
        direction="" if row == "baseline" else direction,
        row=row,
        kind="" if row == "baseline" else kind,
        alpha=0.5,
        task="lift",
        init_state=init_state,
        success=True,
        frames=40.0,
        speed=speed,
        z_sum=5.0,
        z_per_frame=0.1,
        gate_fire_rate=0.5,
        mean_dh=float("nan") if row == "baseline" else 1.0,
        mean_h=10.0,
    )


def test_contrasts_pair_each_method_with_its_null_and_its_other_direction():
    rows = []
    for i in range(8):
        b = 1.0 + 0.1 * i + 0.03 * (i % 3)  # pairs differ, so a wrong pairing changes the test
        rows += [
            _episode("baseline", "", 40 + i, b),
            _episode("dimas", "decrease", 40 + i, b * 0.9 - 0.002 * i),
            _episode("dimas-shuffled", "decrease", 40 + i, b + 0.01 * (-1) ** i, kind="null"),
            _episode("dimas", "increase", 40 + i, b * 1.1 + 0.001 * i),
            _episode("dimas-shuffled", "increase", 40 + i, b * 1.0 - 0.001 * i, kind="null"),
        ]
    cons = {(c["direction"], c["row"], c["other"]): c for c in stats.contrasts(rows)}
    base_mean = np.mean([r["speed"] for r in rows if r["row"] == "baseline"])
    dec = cons[("decrease", "dimas", "dimas-shuffled")]
    want = np.mean([(a["speed"] - o["speed"]) for a, o in zip(rows[1::5], rows[2::5], strict=True)]) / base_mean
    assert dec["n_pairs"] == 8 and dec["delta_pct"] == pytest.approx(100 * want)
    assert dec["as_intended"] and dec["p_holm"] < 0.05  # slower than the null when asked to slow down
    assert cons[("increase", "dimas", "dimas-shuffled")]["as_intended"]  # faster than the null
    both = cons[("decrease − increase", "dimas", "dimas (increase)")]
    assert both["delta_pct"] == pytest.approx(-20, abs=1) and both["as_intended"]
    # a null whose two directions match moves nothing: not as intended
    assert not cons[("decrease − increase", "dimas-shuffled", "dimas-shuffled (increase)")]["as_intended"]
    # a method that does what its null does is not beyond it
    null = {r["init_state"]: r["speed"] for r in rows if r["row"] == "dimas-shuffled" and r["direction"] == "decrease"}
    same = [
        dict(r, speed=null[r["init_state"]] + 0.005 * (-1) ** (r["init_state"] // 2))
        if r["row"] == "dimas" and r["direction"] == "decrease"
        else r
        for r in rows
    ]
    c = {(x["direction"], x["row"], x["other"]): x for x in stats.contrasts(same)}
    assert not c[("decrease", "dimas", "dimas-shuffled")]["as_intended"]


def test_report_says_how_much_of_the_run_its_sessions_recorded():
    killed = {"started": "a", "seconds": None, "new_episodes": None, "complete": False}
    last = {"started": "b", "seconds": 180, "new_episodes": 600, "complete": True}
    text = report._wall({"wall_s": 180, "episodes": 7050, "sessions": [killed, last]})
    assert text.startswith("3.0 min over 2 recorded session(s), 1 of them killed")
    assert "600 of the 7050 episodes ran in recorded sessions" in text
    whole = report._wall({"wall_s": 180, "episodes": 600, "sessions": [last]})
    assert whole == "3.0 min over 1 recorded session(s)"
