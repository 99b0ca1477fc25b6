"""Issue 10 item 13, Python: a 16 MiB header of ~250 k one-byte tensors (the worst case the limits
allow for the header; generated as ``tests/cross/test_reader_memory_native.py`` does) is read by
the reference in bounded time and memory.

Peak RSS growth (``VmHWM``, reset after the imports, in a child process as
``tests/cross/test_reader_memory_native.py`` does for the native and wasm readers) and wall time
of ``read_file``, against the same bound as those: 4 × file + 16 MiB. Measured on the development
machine (2 shared cores, loaded; file 16.2 MiB): first +334 MiB and 8.7 s; then +251 MiB and
3.2 s (the whole-tree walks gone); now +56 MiB and 5–6 s under load: the header is parsed one
member at a time (``strict_json_members``), entries are kept as rows of flat arrays
(``TensorTable``), the depth pre-check runs in 64 KiB chunks, and unknown tensors are not
materialised.
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import textwrap

import pytest

from steermap_export.reference import encode, read_file, synth
from steermap_export.reference.vectors import rng_for, split

MIB = 1 << 20

_CHILD = textwrap.dedent(
    """
    import json, sys, time
    from steermap_export.reference import read_file
    def status(key):
        with open("/proc/self/status") as fh:
            return next(int(x.split()[1]) * 1024 for x in fh if x.startswith(key + ":"))
    try:  # reset the peak-RSS mark (VmHWM) to the current RSS
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        base = status("VmRSS")
    except OSError:
        base = status("VmHWM")
    t = time.perf_counter()
    a = read_file(sys.argv[1])
    dt = time.perf_counter() - t
    print(json.dumps({"n": len(a.tensors), "seconds": dt, "peak_growth": status("VmHWM") - base}))
    """
)


def _many_tensors(path) -> tuple[int, int]:
    """Write the file; (its size, the number of tensor entries in its header)."""
    a = synth.dimas_artifact(rng_for("reader-memory"), d=4, ns=[5], tokens=[0])
    hdr, buf = split(encode(a))
    limit = 16 * MIB
    size = len(json.dumps(hdr, separators=(",", ":")))
    pos, i = len(buf), 0
    while True:
        name = f"x{i}"
        entry = {"dtype": "U8", "shape": [1], "data_offsets": [pos, pos + 1]}
        add = len(json.dumps({name: entry}, separators=(",", ":"))) - 1
        if size + add > limit:
            break
        hdr[name] = entry
        size, pos, i = size + add, pos + 1, i + 1
    text = json.dumps(hdr, separators=(",", ":")).encode()
    assert len(text) <= limit
    data = struct.pack("<Q", len(text)) + text + buf + bytes([1]) * i
    path.write_bytes(data)
    return len(data), len(hdr) - 1


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="needs /proc/self/status (Linux)")
def test_many_tiny_tensors_bounded_time_and_memory(tmp_path):
    path = tmp_path / "many.steer.safetensors"
    size, entries = _many_tensors(path)
    assert entries > 240_000
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-c", _CHILD, str(path)], capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["n"] == 4  # the artifact's own tensors; the unknown ones are ignored (§3.5)
    assert out["peak_growth"] <= 4 * size + 16 * MIB, (out, size)
    assert out["seconds"] < 60, out


@pytest.mark.parametrize("chunk", [1, 2, 3, 5, 1 << 16])
def test_many_tiny_tensors_same_answer(tmp_path, monkeypatch, chunk):
    """The fast paths (text-based depth and surrogate checks) give the walks' answers, whatever
    the chunk boundaries (escaped quotes and backslash runs cut across chunks)."""
    from steermap_export.reference import container
    from steermap_export.reference.container import _check_depth, _max_nesting, strict_json_loads

    monkeypatch.setattr(container, "_NESTING_CHUNK", chunk)
    texts = [
        '{"a":[[{"b":"[[["}]]}',
        "[" * 70 + "]" * 70,
        '{"x\\\\\\"[[":' + "[" * 65 + "]" * 65 + "}",
        "1",
        '["\\\\",' + "[" * 64 + '"\\"["' + "]" * 64 + "]",  # 65 deep, an escaped quote inside
        '["\\\\\\\\\\"[[[[",' + "[" * 63 + '"]]]\\\\"' + "]" * 63 + "]",  # 64 deep
    ]
    for text in texts:
        v = json.loads(text)
        deep = False
        try:
            _check_depth(v)
        except ValueError:
            deep = True
        assert deep == (_max_nesting(text) > 64), text
        if deep:
            with pytest.raises(ValueError):
                strict_json_loads(text)
    with pytest.raises(ValueError, match="surrogate"):
        strict_json_loads('{"a":"\\ud800"}')
    strict_json_loads('{"a":"\\\\ud800"}')  # an escaped backslash, no surrogate
    assert read_file  # imported for the child's module path
