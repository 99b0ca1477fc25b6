"""Peak memory of the reference reader (read_file + deep validation) on hostile but valid files.

Issue 10 items 11 and 12: a low-rank plan must not be expanded to its dense n x k form, a sparse
plan must not build an nnz x d temporary, and ``read_file`` must not ask for ``max_file_bytes``
of buffer up front. Each case runs in a child process that reports the growth of its peak RSS
(``VmHWM`` of ``/proc/self/status``, reset after the imports; ``ru_maxrss`` would carry the
parent's RSS across fork + exec) over its own state after the imports; the bound is a multiple of the file size
plus a constant.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from steermap_export.reference import Artifact, builder, encode, read_file
from steermap_export.reference.deep import barycentric_projection, validate_deep
from steermap_export.reference.errors import SteermapError
from steermap_export.reference.limits import Limits

MIB = 1 << 20
#: allowance for numpy/BLAS work buffers, the interpreter and the per-block temporaries (8 MiB each)
SLACK = 48 * MIB

_CHILD = textwrap.dedent(
    """
    import json, resource, sys
    from steermap_export.reference import read_file
    from steermap_export.reference.deep import validate_deep
    from steermap_export.reference.limits import Limits
    def status(key):
        with open("/proc/self/status") as fh:
            return next(int(x.split()[1]) * 1024 for x in fh if x.startswith(key + ":"))
    try:  # reset the peak-RSS mark (VmHWM) to the current RSS
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        base = status("VmRSS")
    except OSError:
        base = status("VmHWM")
    cap = int(sys.argv[2])
    if cap:  # an address-space cap just above what the process already maps
        vm = status("VmSize")
        resource.setrlimit(resource.RLIMIT_AS, (vm + cap, vm + cap))
    limit = int(sys.argv[3])
    out = {}
    try:
        a = read_file(sys.argv[1], Limits(max_file_bytes=limit) if limit else Limits())
        validate_deep(a)
        out["ok"] = True
    except Exception as e:  # reported to the parent
        out["error"] = f"{type(e).__name__}: {getattr(e, 'code', '')}: {e}"[:500]
    out["peak_growth"] = status("VmHWM") - base
    print(json.dumps(out))
    """
)


def _run_child_checked(path, cap: int = 0, limit: int = 0) -> dict:
    if not os.path.exists("/proc/self/status"):
        pytest.skip("needs /proc/self/status (Linux)")
    return _run_child(path, cap, limit)


def _run_child(path, cap: int = 0, limit: int = 0) -> dict:
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    r = subprocess.run(
        [sys.executable, "-c", _CHILD, str(path), str(cap), str(limit)],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def _manifest(d: int, plan: str) -> dict:
    return builder.new_manifest(
        policy_id="p",
        policy_type="smolvla",
        hook="h",
        hidden_size=d,
        num_steps=1,
        tokens=[0],
        feature_name="speed",
        tau=0.25,
        q_low=0.1,
        q_high=0.4,
        direction="decrease",
        method="dimas",
        calibration="none",
        plan=plan,
        target_samples=True,
        created_at="2025-01-01T00:00:00Z",
    )


def _gate(d: int) -> dict:
    w = np.zeros(d)
    w[0] = 1.0
    return builder.gate_tensors(0, w, 0.0)


def low_rank_artifact(n: int, k: int, d: int, rank: int, seed: int = 0) -> Artifact:
    rng = np.random.default_rng(seed)
    q = rng.uniform(0.1, 1.0, size=(n, rank)).astype(np.float32)
    r = rng.uniform(0.1, 1.0, size=(k, rank)).astype(np.float32)
    g = rng.uniform(0.5, 1.0, size=rank).astype(np.float32)
    t = rng.normal(size=(k, d)).astype(np.float32)
    q64, r64, g64, t64 = (x.astype(np.float64) for x in (q, r, g, t))
    image = ((q64 / g64) @ (r64.T @ t64)) / ((q64 / g64) @ r64.sum(axis=0))[:, None]
    src = rng.normal(size=(n, d))
    tensors = _gate(d) | builder.dimas_tensors(0, src, image, t, low_rank=(q, r, g))
    return Artifact(_manifest(d, "low-rank"), tensors)


def sparse_artifact(n: int, k: int, d: int, nnz: int, seed: int = 0) -> Artifact:
    rng = np.random.default_rng(seed)
    rows = np.concatenate([np.arange(n), rng.integers(0, n, size=nnz - n)])
    cols = rng.integers(0, k, size=nnz)
    vals = rng.uniform(0.1, 1.0, size=nnz).astype(np.float32)
    t = rng.normal(size=(k, d)).astype(np.float32)
    num = np.zeros((n, d))
    np.add.at(num, rows, vals.astype(np.float64)[:, None] * t.astype(np.float64)[cols])
    mass = np.zeros(n)
    np.add.at(mass, rows, vals.astype(np.float64))
    tensors = _gate(d) | builder.dimas_tensors(
        0, rng.normal(size=(n, d)), num / mass[:, None], t, sparse=(rows, cols, vals)
    )
    return Artifact(_manifest(d, "sparse"), tensors)


def dense_artifact(n: int, k: int, d: int, seed: int = 0) -> Artifact:
    rng = np.random.default_rng(seed)
    P = rng.uniform(0.1, 1.0, size=(n, k)).astype(np.float32)
    t = rng.normal(size=(k, d)).astype(np.float32)
    P64 = P.astype(np.float64)
    image = (P64 @ t.astype(np.float64)) / P64.sum(axis=1)[:, None]
    tensors = _gate(d) | builder.dimas_tensors(0, rng.normal(size=(n, d)), image, t, dense=P)
    return Artifact(_manifest(d, "dense"), tensors)


def _write(path, art: Artifact) -> int:
    data = encode(art)
    path.write_bytes(data)
    return len(data)


@pytest.mark.parametrize(
    "name, make",
    [
        # dense form 20000 x 20000 f64 = 3.2 GB; the file is ~1 MB
        ("low-rank", lambda: low_rank_artifact(n=20_000, k=20_000, d=4, rank=2)),
        # an nnz x d temporary would be 200000 x 128 f64 = 205 MB; the file is ~5 MB
        ("sparse", lambda: sparse_artifact(n=500, k=500, d=128, nnz=200_000)),
        ("dense", lambda: dense_artifact(n=1500, k=1500, d=16)),
    ],
)
def test_deep_validation_peak_memory(tmp_path, name, make):
    path = tmp_path / f"{name}.steer.safetensors"
    size = _write(path, make())
    out = _run_child_checked(path)
    assert out.get("ok"), out
    bound = 4 * size + SLACK
    assert out["peak_growth"] <= bound, (name, size, out)


def test_read_file_small_file_under_address_space_cap(tmp_path):
    """An 829-byte-class file reads under a tight RLIMIT_AS (no 4 GiB read buffer up front)."""
    path = tmp_path / "small.steer.safetensors"
    size = _write(path, low_rank_artifact(n=3, k=3, d=2, rank=1))
    assert size < 4096
    out = _run_child_checked(path, cap=256 * MIB)
    assert out.get("ok"), out


def test_read_file_non_regular_is_bounded(tmp_path):
    """/dev/zero (endless) stops at the limit + 1 with limit_exceeded, in bounded memory."""
    if not os.path.exists("/dev/zero"):
        pytest.skip("no /dev/zero")
    out = _run_child_checked("/dev/zero", limit=8 * MIB)
    assert "limit_exceeded" in out.get("error", ""), out
    assert out["peak_growth"] <= 3 * 8 * MIB + SLACK, out
    with pytest.raises(SteermapError) as ei:
        read_file("/dev/zero", Limits(max_file_bytes=1000))
    assert ei.value.code == "limit_exceeded"


def test_read_file_from_pipe(tmp_path):
    """A FIFO is read in chunks to its end and decoded like the regular file."""
    if not hasattr(os, "mkfifo"):
        pytest.skip("no mkfifo")
    art = dense_artifact(n=40, k=30, d=4)
    data = encode(art)
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    writer = subprocess.Popen(
        [sys.executable, "-c", "import sys; open(sys.argv[1], 'wb').write(sys.stdin.buffer.read())", str(fifo)],
        stdin=subprocess.PIPE,
    )
    writer.stdin.write(data)
    writer.stdin.close()
    got = read_file(fifo)
    writer.wait(timeout=30)
    assert got == art
    # and the limit applies while reading a pipe
    writer = subprocess.Popen(
        [sys.executable, "-c", "import sys; open(sys.argv[1], 'wb').write(sys.stdin.buffer.read())", str(fifo)],
        stdin=subprocess.PIPE,
    )
    writer.stdin.write(data)
    writer.stdin.close()
    with pytest.raises(SteermapError) as ei:
        read_file(fifo, Limits(max_file_bytes=len(data) - 1))
    assert ei.value.code == "limit_exceeded"
    writer.kill()
    writer.wait(timeout=30)


def test_regular_file_over_limit_is_refused_before_reading(tmp_path):
    path = tmp_path / "big.steer.safetensors"
    size = _write(path, dense_artifact(n=10, k=10, d=4))
    with pytest.raises(SteermapError) as ei:
        read_file(path, Limits(max_file_bytes=size - 1))
    assert ei.value.code == "limit_exceeded"
    assert read_file(path, Limits(max_file_bytes=size)) is not None


@pytest.mark.parametrize(
    "make",
    [
        lambda: low_rank_artifact(n=37, k=29, d=5, rank=3, seed=1),
        lambda: sparse_artifact(n=31, k=17, d=6, nnz=90, seed=2),
        lambda: dense_artifact(n=23, k=19, d=7, seed=3),
    ],
)
def test_blocked_projection_matches_dense_formula(make, monkeypatch):
    """The blocked / factored computation equals the textbook dense formula to rounding."""
    import steermap_export.reference.deep as deep

    art = make()
    plan = art.manifest["map"]["plan"]
    p = "steps.0."
    t = art.f64(p + "target")
    if plan == "dense":
        P = art.f64(p + "plan.dense")
    elif plan == "low-rank":
        P = (art.f64(p + "plan.q") / art.f64(p + "plan.g")) @ art.f64(p + "plan.r").T
    else:
        P = np.zeros((art.tensors[p + "source"].shape[0], t.shape[0]))
        np.add.at(P, (art.tensors[p + "plan.rows"], art.tensors[p + "plan.cols"]), art.f64(p + "plan.values"))
    want = (P @ t) / P.sum(axis=1)[:, None]
    np.testing.assert_allclose(barycentric_projection(art, 0), want, rtol=1e-12, atol=1e-12)
    monkeypatch.setattr(deep, "_BLOCK_ELEMENTS", 16)  # many small blocks
    np.testing.assert_allclose(barycentric_projection(art, 0), want, rtol=1e-12, atol=1e-12)
    validate_deep(art)
    # a corrupted image row in a later block is found and named
    img = np.array(art.tensors[p + "image"], dtype=np.float32)
    img[-1, -1] += 1.0
    bad = Artifact(art.manifest, art.tensors | {p + "image": img})
    with pytest.raises(SteermapError) as ei:
        validate_deep(bad)
    assert ei.value.code == "image_mismatch"
    n, d = img.shape
    assert f"[{n - 1}, {d - 1}]" in str(ei.value)
