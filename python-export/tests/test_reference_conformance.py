"""The reference passes its own vectors; the vectors are deterministic and well-formed."""

from __future__ import annotations

import json

import msgpack
import numpy as np

from helpers import VECTORS
from steermap_export.reference import Steerer, decode
from steermap_export.reference.conformance import main as conformance_main
from steermap_export.reference.conformance import run_vectors
from steermap_export.reference.errors import ErrorCode
from steermap_export.reference.margins import check_call_margins
from steermap_export.reference.vectors import write_vectors


def index() -> dict:
    return json.loads((VECTORS / "manifest.json").read_text(encoding="utf-8"))


def test_reference_passes_all_vectors():
    results = run_vectors(str(VECTORS))
    failed = [(r.id, r.detail) for r in results if not r.ok]
    assert not failed
    assert len(results) == len(index()["cases"])


def test_runner_cli_output(capsys):
    assert conformance_main([str(VECTORS)]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    n = len(index()["cases"])
    assert last == f"{n} passed, 0 failed"


def test_runner_reports_failures(tmp_path, capsys):
    doc = index()
    # flip one expectation: the runner must report exactly that case
    doc["cases"][0]["expect"] = "invalid"
    doc["cases"][0]["error"] = "truncated"
    for c in doc["cases"]:
        for key in ("artifact", "calls"):
            if key in c:
                c[key] = str(VECTORS / c[key])
    (tmp_path / "manifest.json").write_text(json.dumps(doc))
    assert conformance_main([str(tmp_path)]) == 1
    out = capsys.readouterr().out.strip().splitlines()
    assert out[-1] == f"{len(doc['cases']) - 1} passed, 1 failed"
    assert out[0].startswith(f"FAIL {doc['cases'][0]['id']}")


def test_vectors_are_deterministic(tmp_path):
    write_vectors(str(tmp_path))
    ours = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*") if p.is_file())
    theirs = sorted(p.relative_to(VECTORS) for p in VECTORS.rglob("*") if p.is_file())
    assert ours == theirs
    for rel in ours:
        assert (tmp_path / rel).read_bytes() == (VECTORS / rel).read_bytes(), rel


def test_vector_inventory():
    cases = index()["cases"]
    ids = [c["id"] for c in cases]
    assert len(ids) == len(set(ids))
    valid = [c for c in cases if c["expect"] == "valid"]
    invalid = [c for c in cases if c["expect"] == "invalid"]
    assert len(invalid) >= 25 and len(valid) >= 25
    for c in cases:
        assert c["clause"] and c["description"] and (VECTORS / c["artifact"]).is_file()
        if c["expect"] == "invalid":
            assert c["error"] in ErrorCode.ALL
    # every load-time error code of §8 appears
    load_codes = {c["error"] for c in invalid}
    assert load_codes == {
        "truncated",
        "limit_exceeded",
        "invalid_header",
        "invalid_offsets",
        "missing_manifest",
        "invalid_manifest",
        "unsupported_format",
        "unsupported_version",
        "unsupported_feature",
        "invalid_value",
        "missing_tensor",
        "dtype_mismatch",
        "shape_mismatch",
        "non_finite",
        "image_mismatch",
    }
    call_codes = set()
    for c in valid:
        if "calls" in c:
            for call in msgpack.unpackb((VECTORS / c["calls"]).read_bytes()):
                if "error" in call:
                    call_codes.add(call["error"])
    assert call_codes == {
        "invalid_alpha",
        "step_out_of_range",
        "hidden_size_mismatch",
        "token_out_of_range",
        "non_finite_input",
    }
    total = sum(p.stat().st_size for p in VECTORS.rglob("*") if p.is_file())
    assert total < 2 * 1024 * 1024


def test_vectors_cover_features():
    seen = set()
    for c in index()["cases"]:
        if c["expect"] != "valid":
            continue
        a = decode((VECTORS / c["artifact"]).read_bytes())
        m = a.manifest
        seen |= {
            ("method", m["method"]),
            ("agg", m["gate"]["aggregation"]),
            ("cal", m["gate"]["calibration"]),
            ("dir", m["feature"]["direction"]),
        }
        if m["method"] == "dimas":
            seen.add(("plan", m["map"]["plan"], bool(c.get("deep"))))
        seen |= {("dtype", a.dtype(k)) for k in a.tensors if k.endswith((".source", ".image", ".target"))}
        if m["gate"]["calibration"] == "platt":
            seen.add(("threshold", m["gate"]["threshold"] != 0.5))
    for want in [
        ("method", "dimas"),
        ("method", "mean-difference"),
        ("method", "regression"),
        ("agg", "per-token"),
        ("agg", "majority"),
        ("agg", "token-mean"),
        ("cal", "none"),
        ("cal", "platt"),
        ("dir", "decrease"),
        ("dir", "increase"),
        ("plan", "dense", True),
        ("plan", "low-rank", True),
        ("plan", "sparse", True),
        ("plan", "none", False),
        ("dtype", "F16"),
        ("dtype", "BF16"),
        ("dtype", "F32"),
        ("threshold", True),
        ("threshold", False),
    ]:
        assert want in seen, want


def test_vector_inputs_keep_margins():
    for c in index()["cases"]:
        if c["expect"] != "valid" or "calls" not in c:
            continue
        s = Steerer(decode((VECTORS / c["artifact"]).read_bytes()))
        for call in msgpack.unpackb((VECTORS / c["calls"]).read_bytes()):
            if "error" in call:
                continue
            H = np.frombuffer(call["hidden"], "<f4").reshape(call["n_tokens"], -1)
            check_call_margins(s, call["step"], H)


def test_alpha_zero_vectors_are_bit_exact():
    for c in index()["cases"]:
        if "calls" not in c:
            continue
        for call in msgpack.unpackb((VECTORS / c["calls"]).read_bytes()):
            if "expected" in call and call["alpha"] == 0.0:
                assert call["expected"] == call["hidden"]
