"""Spec §9.2 (issue 10 item 7): re-encoding is byte-identical across writers.

Every valid conformance vector is re-encoded by the Python reference
(``steermap_export.reference.reencode``), by the Rust CLI (``steermap reencode``) and by the wasm
module (``Artifact.toBytes()`` under Node); the three outputs must be the same bytes, must decode
to a valid artifact again, and re-encoding them once more must change nothing (a fixed point).
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from steermap_export.reference import decode
from steermap_export.reference.reencode import reencode

ROOT = Path(__file__).resolve().parents[2]
VECTORS = ROOT / "spec" / "vectors"
WASM_NODE = ROOT / "wasm" / "pkg" / "node" / "steermap_wasm.js"

_NODE_SCRIPT = r"""
const fs = require('fs'), path = require('path');
const wasm = require(process.argv[1]);
const [inDir, outDir] = [process.argv[2], process.argv[3]];
for (const name of fs.readdirSync(inDir)) {
  const a = wasm.loadArtifact(new Uint8Array(fs.readFileSync(path.join(inDir, name))));
  fs.writeFileSync(path.join(outDir, name), a.toBytes());
  a.free();
}
"""


def _valid_cases() -> list[dict]:
    doc = json.loads((VECTORS / "manifest.json").read_text(encoding="utf-8"))
    return [c for c in doc["cases"] if c["expect"] == "valid"]


@pytest.fixture(scope="module")
def reencoded(tmp_path_factory, steermap_cli):
    """{case id: (python, rust, wasm) bytes} for every valid vector."""
    tmp = tmp_path_factory.mktemp("reencode")
    src, rust_dir, wasm_dir = tmp / "in", tmp / "rust", tmp / "wasm"
    for d in (src, rust_dir, wasm_dir):
        d.mkdir()
    out = {}
    for case in _valid_cases():
        name = case["id"] + ".steer.safetensors"
        shutil.copyfile(VECTORS / case["artifact"], src / name)
        r = subprocess.run(
            [str(steermap_cli), "reencode", str(src / name), str(rust_dir / name)], capture_output=True, text=True
        )
        assert r.returncode == 0, f"{case['id']}: {r.stderr}"
    node = shutil.which("node")
    if node is None or not WASM_NODE.exists():
        pytest.fail("node and the wasm build (bash scripts/build-wasm.sh) are required")
    r = subprocess.run(
        [node, "-e", _NODE_SCRIPT, str(WASM_NODE), str(src), str(wasm_dir)], capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr[-2000:]
    for case in _valid_cases():
        name = case["id"] + ".steer.safetensors"
        data = (src / name).read_bytes()
        out[case["id"]] = (reencode(data), (rust_dir / name).read_bytes(), (wasm_dir / name).read_bytes())
    return out


@pytest.mark.parametrize("case_id", [c["id"] for c in _valid_cases()])
def test_reencode_identical(reencoded, case_id):
    py, rust, wasm = reencoded[case_id]
    assert rust == py, f"{case_id}: Rust and Python re-encodes differ"
    assert wasm == py, f"{case_id}: wasm and Python re-encodes differ"
    decode(py)  # still a valid artifact
    assert reencode(py) == py, f"{case_id}: re-encoding is not a fixed point"
