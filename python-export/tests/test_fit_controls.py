"""The demo's controls (fit/baselines.py): target-mean blend, random direction, shuffled labels.

They are CONTROLS, not methods of the paper: each is a valid artifact of an existing method,
labelled in ``provenance.control``, that every runtime applies unchanged.
"""

from __future__ import annotations

import numpy as np
import pytest

from helpers.export import small_data
from steermap_export.errors import ExportError
from steermap_export.fit import FitConfig, SolverConfig, StorageConfig, fit_artifact
from steermap_export.fit.baselines import random_direction_control, shuffle_feature_labels, target_mean_control
from steermap_export.reference import Steerer, decode, encode


@pytest.fixture(scope="module")
def data():
    return small_data(d=8, num_steps=2, episodes_per_task=8, frames=16)


def _dimas(data):
    return fit_artifact(
        data,
        FitConfig(direction="decrease", method="dimas", solver=SolverConfig("emd"), storage=StorageConfig(plan=True)),
    )


def test_target_mean_control_blends_every_firing_token_toward_the_target_mean(data):
    art = _dimas(data)
    ctl = decode(encode(target_mean_control(art)))  # the reader accepts it
    assert ctl.manifest["map"]["plan"] == "none" and ctl.manifest["provenance"]["control"]["kind"] == "target-mean"
    assert not any(".plan." in k for k in ctl.tensors)
    for m in range(2):
        mu = np.asarray(art.tensors[f"steps.{m}.target"], np.float64).mean(0)
        img = np.asarray(ctl.tensors[f"steps.{m}.image"], np.float64)
        assert np.allclose(img, mu, atol=1e-6)
        # the original's images are per-sample, not one point
        assert np.ptp(np.asarray(art.tensors[f"steps.{m}.image"]), axis=0).max() > 1e-3
    h = np.asarray(data.hidden[0][:20], np.float32)
    out, steered = Steerer(ctl).apply(0, h.copy(), 20, 0.5)
    mu = np.asarray(art.tensors["steps.0.target"], np.float64).mean(0)
    for t in steered:
        assert np.allclose(out[t], 0.5 * h[t] + 0.5 * mu, atol=1e-5)
    # same gate as the fitted artifact: the same tokens fire
    _, steered_art = Steerer(art).apply(0, h.copy(), 20, 0.5)
    assert sorted(steered) == sorted(steered_art)


def test_random_direction_control_keeps_the_norm_and_the_gate(data):
    md = fit_artifact(data, FitConfig(direction="increase", method="mean-difference"))
    rd = decode(encode(random_direction_control(md, seed=3)))
    assert rd.manifest["method"] == "mean-difference" and rd.manifest["provenance"]["control"]["seed"] == 3
    for m in range(2):
        a, b = (np.asarray(x.tensors[f"steps.{m}.shift"], np.float64) for x in (md, rd))
        assert np.linalg.norm(b) == pytest.approx(np.linalg.norm(a), rel=1e-6)
        assert abs(a @ b) / (np.linalg.norm(a) * np.linalg.norm(b)) < 0.99  # another direction
        assert np.array_equal(md.tensors[f"steps.{m}.gate.weight"], rd.tensors[f"steps.{m}.gate.weight"])
    again = random_direction_control(md, seed=3)
    assert np.array_equal(again.tensors["steps.0.shift"], rd.tensors["steps.0.shift"])


def test_shuffled_labels_permute_the_feature_only(data):
    sh = shuffle_feature_labels(data, seed=1)
    assert sorted(map(tuple, sh.action)) == sorted(map(tuple, data.action))
    assert not np.array_equal(sh.action, data.action)
    assert all(np.array_equal(a, b) for a, b in zip(sh.hidden, data.hidden, strict=True))
    assert np.array_equal(sh.episode_index, data.episode_index)
    art = fit_artifact(sh, FitConfig(direction="decrease", method="dimas", solver=SolverConfig("emd")))
    assert art.manifest["method"] == "dimas"


def test_controls_reject_the_wrong_method(data):
    md = fit_artifact(data, FitConfig(direction="decrease", method="mean-difference"))
    with pytest.raises(ExportError, match="dimas"):
        target_mean_control(md)
    with pytest.raises(ExportError, match="mean-difference"):
        random_direction_control(_dimas(data))
    no_targets = fit_artifact(data, FitConfig(direction="decrease", method="dimas", solver=SolverConfig("emd")))
    with pytest.raises(ExportError, match="target samples"):
        target_mean_control(no_targets)
