"""Issue 10 item 13: a 16 MiB header of ~250 k tiny tensors is read in memory linear in the file.

The file is the worst case the limits allow for the header (N just under ``max_header_bytes``,
one U8 tensor per ~66 header bytes, all unknown tensors of a small valid artifact). Each reader
runs in a child process; its peak RSS (``ru_maxrss`` of the child) is compared with the same
reader on a small artifact, so the bound is on the growth: peak ≤ 4 × file + 16 MiB.
Measured on the development machine: native CLI 0.49 s and 76 MiB peak (was 617 MiB, 1 s);
wasm under Node 1.1 s (was ~7 s).
"""

from __future__ import annotations

import json
import shutil
import struct
import subprocess
import time
from pathlib import Path

import pytest

from steermap_export.reference import encode, synth
from steermap_export.reference.vectors import rng_for, split

ROOT = Path(__file__).resolve().parents[2]
WASM_NODE = ROOT / "wasm" / "pkg" / "node" / "steermap_wasm.js"
MIB = 1 << 20

_NODE = r"""
const fs = require('fs');
const wasm = require(process.argv[1]);
const a = wasm.loadArtifact(fs.readFileSync(process.argv[2]));  // a Buffer is a Uint8Array: no extra copy
a.free();
"""


def _small_and_big(tmp: Path) -> tuple[Path, Path, int]:
    a = synth.dimas_artifact(rng_for("reader-memory"), d=4, ns=[5], tokens=[0])
    small = encode(a)
    hdr, buf = split(small)
    limit = 16 * MIB
    size = len(json.dumps(hdr, separators=(",", ":")))
    pos, extra, i = len(buf), bytearray(), 0
    while True:
        name = f"x{i}"
        entry = {"dtype": "U8", "shape": [1], "data_offsets": [pos, pos + 1]}
        add = len(json.dumps({name: entry}, separators=(",", ":"))) - 1
        if size + add > limit:
            break
        hdr[name] = entry
        size, pos, i = size + add, pos + 1, i + 1
        extra.append(1)
    text = json.dumps(hdr, separators=(",", ":")).encode()
    assert len(text) <= limit
    big = struct.pack("<Q", len(text)) + text + buf + bytes(extra)
    (tmp / "small.steer.safetensors").write_bytes(small)
    (tmp / "big.steer.safetensors").write_bytes(big)
    return tmp / "small.steer.safetensors", tmp / "big.steer.safetensors", len(big)


def _peak(cmd: list[str]) -> tuple[int, float]:
    """(peak RSS in bytes, wall seconds) of a child process run alone."""
    code = (
        "import resource, subprocess, sys, time, json\n"
        "t = time.perf_counter(); r = subprocess.run(sys.argv[1:], capture_output=True, text=True)\n"
        "dt = time.perf_counter() - t\n"
        "assert r.returncode == 0, r.stderr[-2000:]\n"
        "print(json.dumps([resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024, dt]))\n"
    )
    import sys

    r = subprocess.run([sys.executable, "-c", code, *cmd], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    peak, dt = json.loads(r.stdout.strip().splitlines()[-1])
    return int(peak), float(dt)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    return _small_and_big(tmp_path_factory.mktemp("reader-memory"))


def test_native_cli_memory_linear_in_file(files, steermap_cli):
    small, big, size = files
    base, _ = _peak([str(steermap_cli), "validate", str(small)])
    peak, dt = _peak([str(steermap_cli), "validate", str(big)])
    assert peak - base <= 4 * size + 16 * MIB, (
        f"native peak grew by {(peak - base) / MIB:.0f} MiB for a {size / MIB:.0f} MiB file"
    )
    assert dt < 5.0, f"native validate took {dt:.2f} s"  # target 0.5 s; loose for a shared CI machine


def test_wasm_memory_linear_in_file(files):
    node = shutil.which("node")
    if node is None or not WASM_NODE.exists():
        pytest.fail("node and the wasm build (bash scripts/build-wasm.sh) are required")
    small, big, size = files
    base, _ = _peak([node, "-e", _NODE, str(WASM_NODE), str(small)])
    t = time.perf_counter()
    peak, dt = _peak([node, "-e", _NODE, str(WASM_NODE), str(big)])
    assert peak - base <= 4 * size + 16 * MIB, (
        f"wasm peak grew by {(peak - base) / MIB:.0f} MiB for a {size / MIB:.0f} MiB file"
    )
    assert dt < 10.0, f"wasm load took {dt:.2f} s ({time.perf_counter() - t:.2f} s with the harness)"
