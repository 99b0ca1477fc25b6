"""The Ray executor: a local 2-CPU Ray instance fits the same artifacts, byte for byte, as the local
pool, and writes the same index (fit times aside). Ray is in the ``test`` extra: under CI a missing
``ray`` fails the collection (helpers/skip_policy.py), it is never skipped there."""

from __future__ import annotations

import json

import pytest

from helpers.skip_policy import require

ray = require("ray", lerobot_stack=False)

from test_sweep import BASE, GRID, write_inputs  # noqa: E402

from steermap_export.fit.sweep import run_sweep  # noqa: E402


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield
    ray.shutdown()


def _comparable(row):
    return {k: v for k, v in row.items() if k != "fit_seconds"}


def test_ray_and_local_give_the_same_artifacts_and_index(tmp_path, local_ray):
    template = write_inputs(tmp_path)
    local = run_sweep(template, GRID, tmp_path / "local", base=BASE, executor="local", jobs=2)
    on_ray = run_sweep(template, GRID, tmp_path / "ray", base=BASE, executor="ray")
    assert [_comparable(r) for r in on_ray] == [_comparable(r) for r in local]
    ok = [r for r in local if r["status"] == "ok"]
    assert len(ok) == 5 and len(local) == 24
    for r in ok:
        assert (tmp_path / "ray" / r["artifact"]).read_bytes() == (tmp_path / "local" / r["artifact"]).read_bytes()
    a = json.loads((tmp_path / "local" / "index.json").read_text())
    b = json.loads((tmp_path / "ray" / "index.json").read_text())
    assert b["sweep"]["executor"] == "ray"
    assert [_comparable(r) for r in a["cells"]] == [_comparable(r) for r in b["cells"]]
