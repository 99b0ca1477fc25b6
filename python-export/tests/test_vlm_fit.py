"""The paper demo's VLM mean-difference row is fitted from the same rollouts and tails as the FM
rows, and ``stages.fit_rows`` reuses every artifact file an earlier session wrote, row by row.

The shift of every VLM layer's artifact is checked against the difference of tail means
recomputed here from the raw arrays (own feature formulas, ``np.quantile``, the authors' strict
tail rule), not through the exporter's code."""

from __future__ import annotations

import numpy as np
import pytest

from helpers.skip_policy import require

require("sklearn")

from paper_demo import conditions, stages  # noqa: E402 - examples/ is on sys.path
from steermap_export.data import StepData  # noqa: E402
from steermap_export.reference import read_file  # noqa: E402

N_EP, N_FRAMES, D_FM, D_VLM, N_VLM = 8, 30, 6, 5, 3


def _data():
    rng = np.random.default_rng(0)
    n = N_EP * N_FRAMES
    ep = np.repeat(np.arange(N_EP), N_FRAMES)
    action = rng.normal(size=(n, 7)).astype(np.float32)
    success = ep != 7  # episode 7 fails: its rows are not fitted on (success only)
    data = StepData(
        hidden=[rng.normal(size=(n, D_FM)).astype(np.float32) for _ in range(2)],
        action=action,
        episode_index=ep,
        task_index=(ep % 2).astype(np.int64),
        success=success,
        frame_index=np.tile(np.arange(N_FRAMES), N_EP),
        meta={
            "policy_id": "test/tiny",
            "policy_type": "smolvla",
            "hook": "expert.layers.2",
            "layer": -2,
            "tokens": [0],
        },
    )
    # a VLM capture of the same frames: the features' tails show up in every layer's token mean
    means = rng.normal(size=(n, N_VLM, D_VLM)).astype(np.float32)
    means[:, :, 0] += np.linalg.norm(action[:, :3], axis=1)[:, None]
    vlm = {
        "means": means,
        "action": action.copy(),
        "episode": ep.copy(),
        "frame": data.frame_index.copy(),
        "success": success.copy(),
        "prefix_lengths": np.array([10, 13]),
    }
    return data, vlm


def _tail_mean_difference(h, action, success, feature, direction, tau=0.25):
    phi = np.linalg.norm(action[:, :3].astype(np.float64), axis=1) if feature == "speed" else np.abs(action[:, 2])
    phi, h = phi[success], h[success].astype(np.float64)
    lo, hi = np.quantile(phi, tau), np.quantile(phi, 1 - tau)
    low, high = h[phi < lo].mean(axis=0), h[phi > hi].mean(axis=0)
    return (low - high if direction == "decrease" else high - low), (lo, hi)


def test_vlm_shifts_are_the_tail_mean_differences_of_the_fm_rows_tails(tmp_path):
    data, vlm = _data()
    out = stages.fit_rows(data, tmp_path, rows=["mean-difference", "vlm-mean-difference"], vlm=vlm)
    for feature in conditions.FEATURES:
        for direction in conditions.DIRECTIONS:
            fm = read_file(out[(feature, "mean-difference", direction)]).manifest
            paths = out[(feature, "vlm-mean-difference", direction)]
            assert [p.name for p in paths] == [
                conditions.vlm_artifact_name(feature, "vlm-mean-difference", direction, i) for i in range(N_VLM)
            ]
            for layer, p in enumerate(paths):
                art = read_file(p)
                man = art.manifest
                want, (lo, hi) = _tail_mean_difference(
                    vlm["means"][:, layer], data.action, data.success, feature, direction
                )
                np.testing.assert_allclose(art.tensors["steps.0.shift"], want, rtol=1e-6, atol=1e-6)
                # the FM row's feature, direction, tau and thresholds
                for k in ("name", "tau", "q_low", "q_high", "direction"):
                    assert man["feature"][k] == fm["feature"][k]
                assert man["feature"]["q_low"] == pytest.approx(lo) and man["feature"]["q_high"] == pytest.approx(hi)
                assert man["method"] == "mean-difference" and man["alpha"] == conditions.BASELINE_ALPHA == 1.0
                t = man["target"]
                assert t["hook"].endswith(f"text_model.layers.{layer}") and t["layer"] == layer
                assert t["num_steps"] == 1 and t["tokens"] == [0] and t["hidden_size"] == D_VLM
                assert man["gate"]["aggregation"] == "token-mean"
                assert np.abs(art.tensors["steps.0.gate.weight"]).max() > 0  # gated, as the paper's


def test_a_vlm_capture_of_other_frames_is_refused(tmp_path):
    data, vlm = _data()
    bad = dict(vlm, action=vlm["action"] + 0.1)
    with pytest.raises(SystemExit, match="actions differ"):
        stages.fit_rows(data, tmp_path, rows=["vlm-mean-difference"], vlm=bad)
    with pytest.raises(SystemExit, match="does not pair"):
        stages.fit_rows(data, tmp_path, rows=["vlm-mean-difference"], vlm=dict(vlm, means=vlm["means"][:-1]))
    with pytest.raises(ValueError, match="VLM capture"):
        stages.fit_rows(data, tmp_path, rows=["vlm-mean-difference"])


def test_fit_rows_reuses_every_existing_file_row_by_row(tmp_path, monkeypatch):
    data, vlm = _data()
    fits = []
    real = stages.fit_artifact

    def counting(d, cfg):
        fits.append(cfg.method)
        return real(d, cfg)

    monkeypatch.setattr(stages, "fit_artifact", counting)
    first = stages.fit_rows(data, tmp_path, rows=["mean-difference", "random-direction"])
    assert fits == ["mean-difference"] * 4  # the null is built on the fitted shift, not fitted
    before = {k: (p.read_bytes(), p.stat().st_mtime_ns) for k, p in first.items()}
    for k, p in first.items():
        if k[1] == "random-direction":
            p.unlink()
    fits.clear()
    rows = ["mean-difference", "random-direction", "regression", "vlm-mean-difference"]
    second = stages.fit_rows(data, tmp_path, rows=rows, vlm=vlm)
    # only the new rows are fitted; the null is rebuilt from the mean-difference file, bit for bit
    assert sorted(fits) == sorted(["regression"] * 4 + ["mean-difference"] * 4 * N_VLM)
    for k, (b, t) in before.items():
        assert second[k].read_bytes() == b
        if k[1] == "mean-difference":
            assert second[k].stat().st_mtime_ns == t
    fits.clear()
    stages.fit_rows(data, tmp_path, rows=rows, vlm=vlm)
    assert fits == []  # everything exists: nothing is fitted
