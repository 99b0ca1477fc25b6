"""``steermap-export sweep`` with the local executor: one artifact per cell, bad cells in the index."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from helpers.export import small_data
from steermap_export.cli import main
from steermap_export.data import save_input
from steermap_export.errors import ExportError
from steermap_export.fit import FitConfig, SolverConfig, StorageConfig, fit_artifact, write_artifact
from steermap_export.fit.sweep import INDEX_COLUMNS, expand_grid, load_grid, run_sweep
from steermap_export.reference import read_file

CREATED = "2026-01-01T00:00:00Z"
#: layer 0 and 1 are two recordings; layer "flat" has constant hidden states (Sinkhorn's cost is 0)
GRID = {
    "layer": [0, "flat"],
    "feature": ["speed", "no-such-feature"],
    "method": ["dimas", "mean-difference"],
    "solver": ["pot-emd", "pot-sinkhorn"],
    "tau": [0.25, 0.01],
}
BASE = {"storage.created_at": CREATED, "direction": "decrease"}


def write_inputs(root):
    data = small_data()
    save_input(root / "rollouts-0.npz", data)
    flat = small_data()
    flat.hidden = [np.zeros_like(np.asarray(h)) for h in flat.hidden]
    save_input(root / "rollouts-flat.npz", flat)
    return str(root / "rollouts-{layer}.npz")


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep")
    template = write_inputs(root)
    rows = run_sweep(template, GRID, root / "out", base=BASE, jobs=2)
    return root, template, rows


def _by_name(rows):
    return {r["cell"]: r for r in rows}


def test_grid_expansion_collapses_the_solver_of_baselines():
    cells = expand_grid(GRID, BASE)
    # 2 layers x 2 features x (2 dimas solvers + 1 mean-difference) x 2 tau
    assert len(cells) == 2 * 2 * 3 * 2
    assert len({c.name for c in cells}) == len(cells)
    md = [c for c in cells if c.options["method"] == "mean-difference"]
    assert md and all("solver.name" not in c.options for c in md)
    assert cells[0].name == "layer=0-speed-dimas-pot-emd-tau=0.25"
    assert cells[0].options == {
        **BASE,
        "layer": 0,
        "feature": "speed",
        "method": "dimas",
        "solver.name": "pot-emd",
        "tails.tau": 0.25,
    }


def test_every_cell_is_in_the_index_with_its_error(swept):
    root, _, rows = swept
    by = _by_name(rows)
    assert len(rows) == 24
    ok = {n for n, r in by.items() if r["status"] == "ok"}
    # good cells: speed, tau 0.25, layer 0 with every method/solver, and the flat layer without Sinkhorn
    assert ok == {
        "layer=0-speed-dimas-pot-emd-tau=0.25",
        "layer=0-speed-dimas-pot-sinkhorn-tau=0.25",
        "layer=0-speed-mean-difference-tau=0.25",
        "layer=flat-speed-dimas-pot-emd-tau=0.25",
        "layer=flat-speed-mean-difference-tau=0.25",
    }
    assert by["layer=flat-speed-dimas-pot-sinkhorn-tau=0.25"]["error_code"] == "solver_failed"
    assert by["layer=0-speed-dimas-pot-emd-tau=0.01"]["error_code"] == "too_few_samples"
    assert by["layer=0-no-such-feature-mean-difference-tau=0.25"]["error_code"] == "unknown_feature"
    for r in rows:
        if r["status"] == "ok":
            assert r["error_code"] is None and r["fit_seconds"] > 0 and 0.5 <= r["gate_accuracy_mean"] <= 1
        else:
            assert r["artifact"] is None and r["sha256"] is None and r["error_message"]
    files = sorted(p.name for p in (root / "out" / "cells").glob("*.steer.safetensors"))
    assert files == sorted(f"{n}.steer.safetensors" for n in ok)


def test_an_artifact_is_the_one_fit_writes(swept, tmp_path):
    """A cell's artifact is byte-identical to a plain fit with the cell's options."""
    root, _, rows = swept
    r = _by_name(rows)["layer=0-speed-dimas-pot-emd-tau=0.25"]
    cfg = FitConfig(direction="decrease", solver=SolverConfig("pot-emd"), storage=StorageConfig(created_at=CREATED))
    write_artifact(tmp_path / "a.steer.safetensors", fit_artifact(str(root / "rollouts-0.npz"), cfg))
    cell = (root / "out" / r["artifact"]).read_bytes()
    assert cell == (tmp_path / "a.steer.safetensors").read_bytes()
    import hashlib

    assert hashlib.sha256(cell).hexdigest() == r["sha256"]
    man = read_file(str(root / "out" / r["artifact"])).manifest
    acc = man["provenance"]["gate_accuracy"]
    assert r["gate_accuracy_mean"] == pytest.approx(sum(acc) / len(acc))
    assert r["gate_accuracy_min"] == min(acc)


def test_index_files(swept):
    root, template, rows = swept
    doc = json.loads((root / "out" / "index.json").read_text())
    assert doc["sweep"]["input_template"] == template and doc["sweep"]["executor"] == "local"
    assert [c["cell"] for c in doc["cells"]] == [r["cell"] for r in rows]
    with open(root / "out" / "index.csv", newline="") as f:
        table = list(csv.DictReader(f))
    assert len(table) == len(rows)
    assert set(INDEX_COLUMNS) <= set(table[0]) and {"layer", "feature", "method", "solver.name", "tails.tau"} <= set(
        table[0]
    )
    for t, r in zip(table, rows, strict=True):
        assert t["cell"] == r["cell"] and t["status"] == r["status"] and t["sha256"] == (r["sha256"] or "")
        assert t["error_code"] == (r["error_code"] or "")
    assert table[4]["method"] == "mean-difference" and table[4]["solver.name"] == ""


def test_resume_keeps_finished_cells_and_refits_changed_ones(swept, tmp_path):
    root, template, _ = swept
    grid = {"layer": [0], "method": ["dimas", "mean-difference"], "solver": ["pot-emd"]}
    out = tmp_path / "out"
    first = run_sweep(template, grid, out, base=BASE, jobs=1)
    again = run_sweep(template, grid, out, base=BASE, jobs=1, resume=True)
    assert [r["reused"] for r in again] == [True, True]
    assert [r["sha256"] for r in again] == [r["sha256"] for r in first]
    # a changed artifact is refitted, and so is a cell whose record does not match
    (out / first[0]["artifact"]).write_bytes(b"garbage")
    third = run_sweep(template, grid, out, base=BASE, jobs=1, resume=True)
    assert [r["reused"] for r in third] == [False, True] and third[0]["sha256"] == first[0]["sha256"]


def test_grid_file_and_command_line(swept, tmp_path, capsys):
    root, template, rows = swept
    gf = tmp_path / "grid.toml"
    gf.write_text('[grid]\nmethod = ["dimas", "mean-difference"]\n\n[base]\nsolver = "pot-emd"\n"tails.tau" = 0.25\n')
    assert load_grid(gf) == ({"method": ["dimas", "mean-difference"]}, {"solver": "pot-emd", "tails.tau": 0.25})
    out = tmp_path / "cli"
    rc = main(
        ["sweep", "--input", template, "--output", str(out), "--grid", str(gf), "--layer", "0,flat",
         "--set", f"storage.created_at={CREATED}", "--direction", "decrease", "--jobs", "1", "--quiet"]
    )  # fmt: skip
    assert rc == 0
    got = json.loads((out / "index.json").read_text())["cells"]
    assert [c["cell"] for c in got] == [
        "dimas-decrease-layer=0",
        "dimas-decrease-layer=flat",
        "mean-difference-decrease-layer=0",
        "mean-difference-decrease-layer=flat",
    ]
    ref = _by_name(rows)
    # the same options give the same bytes as the library sweep
    assert got[0]["sha256"] == ref["layer=0-speed-dimas-pot-emd-tau=0.25"]["sha256"]
    assert got[2]["sha256"] == ref["layer=0-speed-mean-difference-tau=0.25"]["sha256"]
    assert "wrote 4 of 4 artifacts" in capsys.readouterr().out


@pytest.mark.parametrize(
    "grid,code",
    [
        ({"no_such_option": [1]}, "invalid_argument"),
        ({"jobs": [2]}, "invalid_argument"),
        ({"method": []}, "invalid_argument"),
    ],
)
def test_bad_grids_fail_before_fitting(tmp_path, grid, code):
    with pytest.raises(ExportError) as e:
        run_sweep(str(tmp_path / "x.npz"), grid, tmp_path / "out")
    assert e.value.code == code


def test_layer_axis_needs_a_template(swept, tmp_path):
    root, _, _ = swept
    rows = run_sweep(str(root / "rollouts-0.npz"), {"layer": [0]}, tmp_path / "o", base=BASE, jobs=1)
    assert rows[0]["status"] == "error" and rows[0]["error_code"] == "invalid_argument"


def test_ray_is_a_clear_missing_dependency(monkeypatch, tmp_path):
    import builtins

    real = builtins.__import__

    def no_ray(name, *a, **kw):
        if name == "ray":
            raise ImportError("No module named 'ray'")
        return real(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    with pytest.raises(ExportError) as e:
        run_sweep(str(tmp_path / "x.npz"), {"method": ["dimas"]}, tmp_path / "o", executor="ray")
    assert e.value.code == "missing_dependency" and "steermap-export[ray]" in e.value.message
