"""Every bad input fails fast with a clear, stable error code -- before any solver or SVM runs."""

from __future__ import annotations

import numpy as np
import pytest

import steermap_export.fit.fitter as fitter
import steermap_export.fit.methods as fitmod
from helpers.export import small_data
from steermap_export.data import load_input, save_input
from steermap_export.errors import ExportError
from steermap_export.fit import fit_artifact


@pytest.fixture
def no_compute(monkeypatch):
    """Make any long computation an immediate test failure."""

    def boom(*a, **k):
        raise AssertionError("computation started before the input was rejected")

    monkeypatch.setattr(fitmod, "solve", boom)
    monkeypatch.setattr(fitter, "fit_gate", boom)
    monkeypatch.setattr(fitmod, "fit_ridge", boom)


def _code(fn, **kw):
    with pytest.raises(ExportError) as ei:
        fn(**kw)
    assert isinstance(ei.value, ValueError) and ei.value.message
    return ei.value.code


@pytest.fixture
def data():
    return small_data()


def test_unknown_names(data, no_compute):
    assert _code(lambda: fit_artifact(data, feature="jerk")) == "unknown_feature"
    assert _code(lambda: fit_artifact(data, solver="hungarian")) == "unknown_solver"
    assert _code(lambda: fit_artifact(data, solver="emd", solver_params={"bogus": 1})) == "unknown_solver"
    assert _code(lambda: fit_artifact(data, method="pca")) == "unknown_method"
    assert _code(lambda: fit_artifact(data, split="setting-9")) == "unknown_split"
    assert _code(lambda: fit_artifact(data, direction="sideways")) == "invalid_argument"


def test_bad_ranges(data, no_compute):
    assert _code(lambda: fit_artifact(data, tau=0.7)) == "invalid_argument"
    assert _code(lambda: fit_artifact(data, alpha=1.5)) == "invalid_argument"
    assert _code(lambda: fit_artifact(data, gate_threshold=1.0)) == "invalid_argument"
    assert _code(lambda: fit_artifact(data, tokens=[2, 1])) == "invalid_argument"
    assert _code(lambda: fit_artifact(data, store_plan=True, store_targets=False)) == "invalid_argument"


def test_too_few_tail_samples(data, no_compute):
    assert _code(lambda: fit_artifact(data, min_tail_samples=10_000)) == "too_few_samples"
    tiny = small_data(episodes_per_task=1, frames=6, n_suites=1, tasks_per_suite=1)
    assert _code(lambda: fit_artifact(tiny)) in ("too_few_samples", "single_class")


def test_single_class_gate(data, no_compute):
    data.action[:, :3] = [0.1, 0.0, 0.0]  # constant speed: q_low == q_high, the low tail is empty
    assert _code(lambda: fit_artifact(data)) == "single_class"


def test_non_finite_activations_and_actions(no_compute):
    d1 = small_data()
    d1.hidden[1][7, 3] = np.nan
    assert _code(lambda: fit_artifact(d1)) == "input_non_finite"
    d2 = small_data()
    d2.hidden[0][0, 0] = np.inf
    assert _code(lambda: fit_artifact(d2)) == "input_non_finite"
    d3 = small_data()
    d3.action[5, 2] = np.inf
    assert _code(lambda: fit_artifact(d3)) == "input_non_finite"


def test_shape_and_step_mismatches(tmp_path, no_compute):
    d = small_data()
    d.hidden[1] = d.hidden[1][:-1]
    assert _code(lambda: fit_artifact(d)) == "input_shape"
    d = small_data()
    d.hidden[1] = d.hidden[1][:, :-1]
    assert _code(lambda: fit_artifact(d)) == "input_shape"
    d = small_data()
    d.success = d.success[:-3]
    assert _code(lambda: fit_artifact(d)) == "input_shape"
    d = small_data()
    assert _code(lambda: fit_artifact(d, steps="0,5")) == "step_mismatch"
    assert _code(lambda: fit_artifact(d, steps="zero")) == "step_mismatch"
    # a file whose steps are not contiguous
    p = save_input(tmp_path / "gap", small_data(num_steps=3))
    (p / "steps.1.hidden.npy").unlink()
    assert _code(lambda: load_input(p)) == "step_mismatch"
    d = small_data()
    d.action = d.action[:, :2]
    assert _code(lambda: fit_artifact(d, feature="speed")) == "input_shape"


def test_episode_labels_must_be_consistent(no_compute):
    d = small_data()
    d.task_index = d.task_index.copy()
    d.task_index[0] = 3  # episode 0 now spans two tasks
    assert _code(lambda: fit_artifact(d)) == "invalid_input"


def test_missing_input_and_target(tmp_path, no_compute):
    assert _code(lambda: fit_artifact(tmp_path / "nope.npz")) == "input_io"
    d = small_data()
    d.meta = {}
    assert _code(lambda: fit_artifact(d)) == "invalid_argument"  # policy_id etc. required


def test_input_formats_roundtrip(tmp_path):
    d = small_data()
    for target in (tmp_path / "a.npz", tmp_path / "dir"):
        back = load_input(save_input(target, d))
        assert back.num_steps == 2 and back.meta == d.meta
        np.testing.assert_array_equal(np.asarray(back.hidden[1]), d.hidden[1])
    import json

    from safetensors.numpy import save_file

    arrs = {f"steps.{m}.hidden": h for m, h in enumerate(d.hidden)}
    arrs |= {
        "action": d.action,
        "episode_index": d.episode_index,
        "task_index": d.task_index,
        "success": d.success.astype(np.uint8),
    }
    save_file(arrs, str(tmp_path / "x.safetensors"), metadata={"steermap_input": json.dumps(d.meta)})
    back = load_input(tmp_path / "x.safetensors")
    assert back.meta["policy_id"] == d.meta["policy_id"] and back.success.dtype == bool
