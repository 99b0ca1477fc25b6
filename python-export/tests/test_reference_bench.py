"""The benchmark artifact generator (small sizes here; the CLI writes the paper size)."""

from __future__ import annotations

from steermap_export.reference import bench, decode, encode


def test_bench_artifact_is_valid_deterministic_and_fires():
    for iso in (False, True):
        a = bench.make_artifact(isotropic=iso, n=60, d=24, steps=2)
        data = encode(a)
        assert encode(bench.make_artifact(isotropic=iso, n=60, d=24, steps=2)) == data
        back = decode(data)
        assert back.manifest["gate"]["calibration"] == "platt" and back.tokens == [0]
        assert len(bench.bench_inputs(back)) == 2  # raises if the gate does not fire
        assert bench.time_apply(back, 1) > 0


def test_bench_cli(tmp_path, capsys):
    import steermap_export.reference.bench as b

    orig = b.make_artifact
    b.make_artifact = lambda isotropic=False: orig(isotropic, n=40, d=16, steps=3)
    try:
        p = tmp_path / "bench.steer.safetensors"
        assert b.main(["--write", str(p)]) == 0
        assert b.main(["--time", str(p), "--iters", "2"]) == 0
    finally:
        b.make_artifact = orig
    line = capsys.readouterr().out.strip().splitlines()[-1]
    key, value = line.split("=")
    assert key == "reference_apply_us_per_step" and float(value) > 0
