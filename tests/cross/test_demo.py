"""The synthetic example (examples/synthetic/run.py) end to end: every stage must produce valid
output, and every artifact must move speed the intended way as read by an independent probe.

The example reads speed with a closed-form ridge probe fitted on the training rows: for the
regression baseline that is the very model the artifact was fitted with (scikit-learn ``Ridge``,
alpha 1), so "the probe moved" would only say the map hits its own target. The check here uses a
different model (k-nearest-neighbours regression, non-linear, no shared fitting code) fitted on
held-out episodes the artifacts never saw, and scores the steering on other held-out episodes."""

import json

import numpy as np
from sklearn.neighbors import KNeighborsRegressor

from steermap_export.data import make_synthetic
from steermap_export.data.features import speed
from steermap_export.fit.splits import make_split
from steermap_export.fit.tails import compute_tails
from steermap_export.reference import Steerer, read_file

# the example's data and split (examples/synthetic/run.py main: seed 7, 10 episodes per task, 30 frames)
D, STEPS = 32, 2


def test_synthetic_example_runs_end_to_end(tmp_path, monkeypatch, repo_root, steermap_cli, synthetic_example):
    monkeypatch.chdir(repo_root)
    argv = ["--out", str(tmp_path), "--d", str(D), "--steps", str(STEPS), "--steermap", str(steermap_cli)]
    assert synthetic_example.main(argv) == 0
    rows = json.loads((tmp_path / "summary.json").read_text())
    assert len(rows) == 6
    for r in rows:
        assert (tmp_path / r["artifact"]).is_file()
        assert r["rust_vs_reference_max_abs_diff"] <= 1e-5
        assert r["gate_fired_source"] > 0.8 and r["gate_fired_target"] < 0.2, r
    assert "| artifact |" in (tmp_path / "summary.md").read_text()

    data = make_synthetic(d=D, num_steps=STEPS, episodes_per_task=10, frames=30, seed=7)
    split = make_split(data, "episodes-suite", train_episodes=0.7)
    phi = speed(data.action)
    tails = compute_tails(phi[split.train], tau=0.25)
    ep = data.episode_index
    held_eps = np.unique(ep[split.test])
    probe_rows = split.test & np.isin(ep, held_eps[::2])  # the probe's episodes
    eval_rows = split.test & ~np.isin(ep, held_eps[::2])  # scored here; seen by neither the fit nor the probe
    assert probe_rows.sum() > 100 and eval_rows.sum() > 100
    probes = [
        KNeighborsRegressor(n_neighbors=10).fit(np.asarray(data.hidden[m], np.float64)[probe_rows], phi[probe_rows])
        for m in range(STEPS)
    ]
    for r in rows:
        art = read_file(tmp_path / r["artifact"])
        assert art.manifest["feature"]["direction"] == r["direction"]
        sign = -1.0 if r["direction"] == "decrease" else 1.0
        src = eval_rows & ((phi > tails.q_high) if sign < 0 else (phi < tails.q_low))
        steerer = Steerer(art)
        before, after = [], []
        for m in range(STEPS):
            h = np.asarray(data.hidden[m], np.float32)[src]
            out = np.stack([steerer.apply(m, row[None], 1, r["alpha"])[0][0] for row in h])
            before.append(probes[m].predict(h.astype(np.float64)))
            after.append(probes[m].predict(out.astype(np.float64)))
        b, a = np.concatenate(before), np.concatenate(after)
        moved = sign * (a - b)
        # measured: mean moves 0.12-0.31 (speed units; the tails are ~0.4 apart), 89-100 % of rows
        assert moved.mean() > 0.05 and np.mean(moved > 0) > 0.75, (r["artifact"], moved.mean(), np.mean(moved > 0))
