"""Steps fitted in parallel processes give the same artifact, byte for byte, as one process."""

from __future__ import annotations

import numpy as np
import pytest

from helpers.export import small_data
from steermap_export.errors import ExportError
from steermap_export.fit import FitConfig, SolverConfig, StorageConfig, fit_artifact, write_artifact
from steermap_export.fit.fitter import AUTO_PARALLEL_MIN_VALUES, resolve_jobs

CREATED = "2026-01-01T00:00:00Z"


@pytest.fixture(scope="module")
def data():
    # 4 steps, d = 24: the gate's SVM, the exact solver and the image GEMMs all run per step
    return small_data(d=24, num_steps=4, episodes_per_task=6, frames=14)


def _bytes(tmp_path, name, data, **kw):
    cfg = FitConfig(direction="decrease", storage=StorageConfig(plan=True, created_at=CREATED), **kw)
    path = tmp_path / f"{name}.steer.safetensors"
    write_artifact(path, fit_artifact(data, cfg))
    return path.read_bytes()


@pytest.mark.parametrize(
    "method,solver",
    # native and POT solvers (sparse, dense and low-rank plans) and a baseline
    [("dimas", "emd"), ("dimas", "sinkhorn"), ("dimas", "pot-emd"), ("dimas", "pot-sinkhorn"), ("regression", "emd")],
    ids=["dimas-emd", "dimas-sinkhorn", "dimas-pot-emd", "dimas-pot-sinkhorn", "regression"],
)
def test_one_and_two_jobs_give_the_same_bytes(tmp_path, data, method, solver):
    one = _bytes(tmp_path, "one", data, method=method, solver=SolverConfig(solver), jobs=1)
    two = _bytes(tmp_path, "two", data, method=method, solver=SolverConfig(solver), jobs=2)
    assert one == two


def test_blas_threads_do_not_change_the_bytes(tmp_path):
    """This input's POT cost matrix differs in the last bit between 1 and 2 OpenBLAS threads, which
    changes an exact plan: steps are fitted with one BLAS thread whatever the caller's setting."""
    from threadpoolctl import threadpool_limits

    d64 = small_data(d=64, num_steps=4, episodes_per_task=10, frames=20)
    kw = dict(feature="z-displacement", solver=SolverConfig("pot-emd"), jobs=1)
    with threadpool_limits(limits=2, user_api="blas"):
        two_threads = _bytes(tmp_path, "t2", d64, **kw)
    with threadpool_limits(limits=1, user_api="blas"):
        one_thread = _bytes(tmp_path, "t1", d64, **kw)
    assert two_threads == one_thread == _bytes(tmp_path, "j2", d64, **(kw | {"jobs": 2}))


def test_a_failing_step_in_a_worker_raises_its_export_error(data):
    # every step of this input has a constant hidden state: the Sinkhorn cost is all zeros
    flat = small_data(d=8, num_steps=2, episodes_per_task=6, frames=14)
    flat.hidden = [np.zeros_like(np.asarray(h)) for h in flat.hidden]
    cfg = FitConfig(direction="decrease", solver=SolverConfig("pot-sinkhorn"), jobs=2)
    with pytest.raises(ExportError) as e:
        fit_artifact(flat, cfg)
    assert e.value.code == "solver_failed"


def test_a_lambda_feature_falls_back_to_one_process(tmp_path, data):
    """A custom feature that cannot be pickled cannot reach a spawned worker: the fit runs here."""
    from steermap_export.data.features import speed

    kw = dict(feature=lambda a: speed(a), feature_definition="speed", solver=SolverConfig("pot-emd"))
    assert _bytes(tmp_path, "lam", data, jobs=2, **kw) == _bytes(tmp_path, "ref", data, jobs=1, **kw)


def test_jobs_option():
    assert resolve_jobs(4, 10) == 4
    assert resolve_jobs(4, 2) == 2  # never more workers than steps
    assert resolve_jobs(None, 10, AUTO_PARALLEL_MIN_VALUES - 1) == 1  # small steps stay in-process
    assert resolve_jobs(None, 1, AUTO_PARALLEL_MIN_VALUES) == 1
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(ExportError) as e:
            FitConfig(direction="decrease", jobs=bad)
        assert e.value.code == "invalid_argument"
