"""The steermap-export console script: synth -> fit -> read back; convert-legacy; bad input; no partial output."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

import steermap_export.fit.methods as fitmod
from helpers.export import rust_cross_check, small_data
from steermap_export.cli import main
from steermap_export.data import load_input, save_input
from steermap_export.reference import read_file, validate_deep


@pytest.fixture(scope="module")
def input_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("cli") / "synth.npz"
    assert (
        main(
            ["synth", "--output", str(p), "--d", "8", "--num-steps", "2", "--episodes-per-task", "5", "--frames", "12"]
        )
        == 0
    )
    return p


@pytest.mark.parametrize(
    "args",
    [
        ["--method", "dimas", "--solver", "emd", "--store-plan", "--direction", "decrease"],
        [
            "--method",
            "dimas",
            "--solver",
            "pot-lowrank",
            "--solver-params",
            '{"numItermax": 20}',
            "--direction",
            "increase",
            "--steps",
            "1",
            "--store-plan",
        ],
        ["--method", "mean-difference", "--direction", "increase", "--split", "2"],
        [
            "--method",
            "regression",
            "--direction",
            "decrease",
            "--feature",
            "z-displacement",
            "--split",
            "cross-suite",
            "--train-suite",
            "suite-0",
            "--test-suite",
            "suite-1",
            "--min-tail-samples",
            "5",
        ],
    ],
)
def test_fit_command(input_file, tmp_path, args, capsys, steermap_bin):
    out = tmp_path / "a.steer.safetensors"
    rc = main(
        [
            "fit",
            "--input",
            str(input_file),
            "--output",
            str(out),
            "--no-progress",
            "--no-gate-cv",
            "--policy-id",
            "test/policy",
            "--created-at",
            "2025-01-01T00:00:00Z",
            *args,
        ]
    )
    assert rc == 0, capsys.readouterr().err
    art = read_file(out)
    validate_deep(art)
    assert art.manifest["target"]["policy_id"] == "test/policy"
    assert art.manifest["provenance"]["created_at"] == "2025-01-01T00:00:00Z"
    assert "wrote" in capsys.readouterr().out
    rust_cross_check(steermap_bin, art, tmp_path / "rust", load_input(input_file).hidden)


def test_fit_bad_input_exit_code_and_message(input_file, tmp_path, capsys):
    out = tmp_path / "bad.steer.safetensors"
    rc = main(
        ["fit", "--input", str(input_file), "--output", str(out), "--direction", "decrease", "--solver", "simplex"]
    )
    assert rc == 1 and "error[unknown_solver]: " in capsys.readouterr().err and not out.exists()
    d = small_data()
    d.hidden[0][3, 1] = np.nan
    bad_in = save_input(tmp_path / "nan.npz", d)
    rc = main(["fit", "--input", str(bad_in), "--output", str(out), "--direction", "decrease"])
    assert rc == 1 and "error[input_non_finite]: " in capsys.readouterr().err and not out.exists()


def test_interrupted_fit_leaves_no_artifact(input_file, tmp_path, monkeypatch, capsys):
    out = tmp_path / "int.steer.safetensors"
    calls = {"n": 0}
    real = fitmod.solve

    def interrupt(*a, **k):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(fitmod, "solve", interrupt)
    rc = main(
        [
            "fit",
            "--input",
            str(input_file),
            "--output",
            str(out),
            "--direction",
            "decrease",
            "--solver",
            "emd",
            "--no-progress",
        ]
    )
    assert rc == 130 and not out.exists()
    assert not list(tmp_path.glob("*.tmp")) and not list(tmp_path.glob(".*tmp"))


def test_convert_legacy_command(tmp_path, capsys):
    from test_legacy import build_legacy_dict

    obj = build_legacy_dict(small_data(seed=5, num_steps=1), numItermax=20)
    src = tmp_path / "FM_steering_vecs_OT_speed.pt"
    src.write_bytes(pickle.dumps(obj))
    out = tmp_path / "legacy.steer.safetensors"
    rc = main(
        [
            "convert-legacy",
            str(src),
            "--direction",
            "decrease",
            "--output",
            str(out),
            "--policy-id",
            "lerobot/smolvla_libero",
            "--policy-type",
            "smolvla",
            "--store-plan",
        ]
    )
    assert rc == 0, capsys.readouterr().err
    validate_deep(read_file(out))
    rc = main(["convert-legacy", str(src), "--direction", "decrease", "--output", str(out)])
    assert rc == 1 and "error[invalid_argument]: " in capsys.readouterr().err


def test_error_convention_usage_errors_exit_2(input_file, tmp_path, capsys):
    """error[<code>]: <message> and exit 1 for exporter errors (above); argparse's exit 2 for usage."""
    with pytest.raises(SystemExit) as e:
        main(["fit", "--input", str(input_file), "--output", str(tmp_path / "x"), "--direction", "sideways"])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        main(
            [
                "fit",
                "--input",
                str(input_file),
                "--output",
                str(tmp_path / "x"),
                "--direction",
                "decrease",
                "--target.tokens",
                "zero",
            ]
        )
    assert e.value.code == 2 and "comma-separated integers" in capsys.readouterr().err


def test_dotted_flags_and_old_spellings_fit_the_same_bytes(input_file, tmp_path):
    """The dotted options (generated from FitConfig) and the 0.1 spellings are the same fit."""
    common = ["--input", str(input_file), "--progress=false", "--direction", "increase", "--method", "dimas"]
    new = [
        "--solver.name",
        "emd",
        "--storage.plan",
        "--gate.C",
        "0.2",
        "--gate.oof_accuracy",
        "false",
        "--target.policy_id",
        "test/policy",
        "--target.tokens",
        "0",
        "--tails.min_samples",
        "5",
        "--split.setting",
        "2",
        "--split.train_episodes",
        "3",
        "--storage.created_at",
        "2025-01-01T00:00:00Z",
    ]
    old = [
        "--solver",
        "emd",
        "--store-plan",
        "--gate-c",
        "0.2",
        "--no-gate-cv",
        "--policy-id",
        "test/policy",
        "--tokens",
        "0",
        "--min-tail-samples",
        "5",
        "--split",
        "2",
        "--train-episodes",
        "3",
        "--created-at",
        "2025-01-01T00:00:00Z",
    ]
    a, b = tmp_path / "new.steer.safetensors", tmp_path / "old.steer.safetensors"
    assert main(["fit", *common, "--output", str(a), *new]) == 0
    assert main(["fit", *common, "--output", str(b), *old]) == 0
    assert a.read_bytes() == b.read_bytes()
