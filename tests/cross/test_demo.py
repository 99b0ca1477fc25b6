"""The synthetic example (examples/synthetic/run.py) end to end: every stage must produce valid
output and the steering must move the probed feature the intended way."""

import json


def test_synthetic_example_runs_end_to_end(tmp_path, monkeypatch, repo_root, steermap_cli, synthetic_example):
    monkeypatch.chdir(repo_root)
    argv = ["--out", str(tmp_path), "--d", "32", "--steps", "2", "--steermap", str(steermap_cli)]
    assert synthetic_example.main(argv) == 0
    rows = json.loads((tmp_path / "summary.json").read_text())
    assert len(rows) == 6
    for r in rows:
        assert (tmp_path / r["artifact"]).is_file()
        assert r["rust_vs_reference_max_abs_diff"] <= 1e-5
        assert r["gate_fired_source"] > 0.8 and r["gate_fired_target"] < 0.2, r
        moved = r["probe_speed_after"] - r["probe_speed_before"]
        assert (moved < 0) if r["direction"] == "decrease" else (moved > 0), r
    assert "| artifact |" in (tmp_path / "summary.md").read_text()
