"""Container, manifest and tensor validation; encode/decode round trips; file I/O."""

from __future__ import annotations

import copy
import json
import os
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from steermap_export.reference import (
    Artifact,
    BF16Array,
    Limits,
    Steerer,
    SteermapError,
    canonical_manifest_json,
    decode,
    encode,
    read_file,
    synth,
    validate_deep,
    write_file,
)
from steermap_export.reference.codec import encode_unchecked
from steermap_export.reference.container import build_raw, parse_container


def small(**kw) -> Artifact:
    rng = np.random.default_rng(kw.pop("seed", 0))
    return synth.dimas_artifact(rng, **({"d": 4, "ns": [3], "tokens": [0]} | kw))


def code(fn, *a, **kw) -> str:
    with pytest.raises(SteermapError) as ei:
        fn(*a, **kw)
    return ei.value.code


def test_encode_is_deterministic_and_round_trips():
    a = small(plan="sparse", ks=[4], dtypes=("bf16", "f16", "f32"))
    b1, b2 = encode(a), encode(copy.deepcopy(a))
    assert b1 == b2
    back = decode(b1)
    assert back == a
    assert encode(back) == b1
    assert isinstance(back.tensors["steps.0.source"], BF16Array)
    assert back.tensors["steps.0.image"].dtype == np.float16


def test_single_metadata_key_and_canonical_manifest():
    a = small()
    data = encode(a)
    c = parse_container(data)
    assert list(c.metadata) == ["steermap"]
    text = c.metadata["steermap"]
    assert text == canonical_manifest_json(a.manifest)
    assert text == json.dumps(json.loads(text), sort_keys=True, separators=(",", ":"), ensure_ascii=False)


def test_manifest_key_order_does_not_change_bytes():
    a = small()
    rev = Artifact(dict(reversed(list(a.manifest.items()))), dict(reversed(list(a.tensors.items()))))
    assert encode(rev) == encode(a)


def test_numpy_scalars_in_manifest_are_normalised():
    a = small()
    a.manifest["alpha"] = np.float32(0.5)
    a.manifest["target"]["hidden_size"] = np.int64(4)
    a.manifest["target"]["tokens"] = np.array([0])
    assert decode(encode(a)).manifest["alpha"] == 0.5


def test_non_contiguous_input_arrays_are_written_correctly():
    a = small()
    X = np.asfortranarray(np.asarray(a.tensors["steps.0.source"]))
    a.tensors["steps.0.source"] = X
    a.tensors["steps.0.gate.weight"] = np.repeat(a.tensors["steps.0.gate.weight"], 2)[::2]
    back = decode(encode(a))
    assert np.array_equal(back.tensors["steps.0.source"], X)


def test_encode_rejects_what_decode_rejects():
    a = small()
    a.manifest["alpha"] = float("nan")
    assert code(encode, a) == "invalid_manifest"
    a = small()
    a.manifest["alpha"] = 2
    assert code(encode, a) == "invalid_value"
    a = small()
    a.tensors["steps.0.source"] = a.tensors["steps.0.source"].astype(np.float16)
    assert code(encode, a) == "dtype_mismatch"
    a = small()
    a.tensors["x.complex"] = np.zeros(2, np.complex64)
    assert code(encode, a) == "dtype_mismatch"


def test_write_file_atomic(tmp_path):
    p = tmp_path / "a.steer.safetensors"
    a = small()
    write_file(p, a)
    assert read_file(p) == a
    before = p.read_bytes()
    bad = small()
    bad.manifest["alpha"] = 3
    with pytest.raises(SteermapError):
        write_file(p, bad)
    assert p.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["a.steer.safetensors"]


def test_write_file_io_error(tmp_path):
    assert code(write_file, tmp_path / "missing-dir" / "x.steer.safetensors", small()) == "io"
    assert code(read_file, tmp_path / "nope.steer.safetensors") == "io"


def test_read_file_checks_size_first(tmp_path):
    p = tmp_path / "a.steer.safetensors"
    write_file(p, small())
    size = p.stat().st_size
    assert code(read_file, p, Limits(max_file_bytes=size - 1)) == "limit_exceeded"
    read_file(p, Limits(max_file_bytes=size))


def test_configurable_limits():
    a = small(plan="low-rank", ks=[5], rank=2)
    data = encode(a)
    assert code(decode, data, Limits(max_samples=2)) == "limit_exceeded"  # n = 3
    assert code(decode, data, Limits(max_samples=4)) == "limit_exceeded"  # k = 5
    assert code(decode, data, Limits(max_rank=1)) == "limit_exceeded"
    assert code(decode, data, Limits(max_hidden_size=3)) == "limit_exceeded"
    n = struct.unpack("<Q", data[:8])[0]
    assert code(decode, data, Limits(max_header_bytes=n - 1)) == "limit_exceeded"
    decode(data, Limits(max_header_bytes=n))
    m = len(parse_container(data).metadata["steermap"].encode())
    assert code(decode, data, Limits(max_manifest_bytes=m - 1)) == "limit_exceeded"
    decode(data, Limits(max_manifest_bytes=m))
    s = small(plan="sparse", ks=[4])
    z = s.tensors["steps.0.plan.rows"].size
    assert code(decode, encode(s), Limits(max_samples=z - 1)) == "limit_exceeded"


def test_manifest_limit_counts_utf8_bytes():
    a = small()
    a.manifest["provenance"]["note"] = "é" * 100
    data = encode(a)
    chars = len(parse_container(data).metadata["steermap"])
    assert code(decode, data, Limits(max_manifest_bytes=chars + 50)) == "limit_exceeded"


def test_structure_limit_before_shape_of_later_tensor():
    a = small()
    a.tensors["steps.0.image"] = np.zeros((2, 4), np.float32)
    assert code(decode, encode_unchecked(a.manifest, a.tensors), Limits(max_samples=2)) == "limit_exceeded"


def test_lone_surrogate_in_header_is_invalid_header():
    a = small()
    data = encode(a)
    c = parse_container(data)
    text = bytes(data[8 : 8 + c.header_len]).decode().rstrip()
    text = text.replace('"steps.0.gate.bias"', '"steps.0.gate.bias\\ud800"')
    assert code(decode, build_raw(text, bytes(data[8 + c.header_len :]))) == "invalid_header"


def test_number_overflowing_binary64_is_invalid_manifest():
    a = small()
    text = canonical_manifest_json(a.manifest).replace('"provenance":{', '"provenance":{"x":1e400,', 1)
    assert code(decode, encode_unchecked(text, a.tensors)) == "invalid_manifest"


def test_deep_validation_on_valid_and_linear():
    validate_deep(decode(encode(small(plan="dense", ks=[4]))))
    validate_deep(decode(encode(small())))  # no plan: nothing to check
    rng = np.random.default_rng(1)
    validate_deep(synth.linear_artifact(rng, d=3, M=1, tokens=[0], method="regression"))


def test_deep_tolerance_edges():
    a = small(plan="dense", ks=[4])
    from steermap_export.reference.deep import barycentric_projection

    B = barycentric_projection(a, 0)
    for frac, ok in ((0.5, True), (1.5, False)):
        Y = B.copy()
        Y[0, 0] = B[0, 0] + frac * 1e-4 * (1 + abs(B[0, 0]))
        a.tensors["steps.0.image"] = Y.astype(np.float32)
        if ok:
            validate_deep(a)
        else:
            assert code(validate_deep, a) == "image_mismatch"


def test_unknown_tensors_are_ignored_and_not_materialised():
    # §3.5: an unknown tensor (here NaN, which a known one may not hold) is ignored; the decoded
    # artifact is what §4.1 lists (§9.2), as in the Rust core, so ~250 k unknown tensors in a
    # 16 MiB header cost no array each (§7).
    a = small()
    a.tensors["x.nan"] = np.array([np.nan], np.float32)
    back = decode(encode(a))
    assert "x.nan" not in back.tensors
    assert sorted(back.tensors) == sorted(k for k in a.tensors if k != "x.nan")


# ------------------------------------------------------------- hypothesis round trip


@st.composite
def artifacts(draw):
    method = draw(st.sampled_from(["dimas", "mean-difference", "regression"]))
    d = draw(st.integers(1, 6))
    M = draw(st.integers(1, 3))
    tokens = sorted(draw(st.sets(st.integers(0, 6), min_size=1, max_size=4)))
    calibration = draw(st.sampled_from(["none", "platt"]))
    aggregation = draw(st.sampled_from(["per-token", "majority", "token-mean"]))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    threshold = draw(st.floats(0.01, 0.99))
    alpha = draw(st.floats(0, 1))
    if method == "dimas":
        plan = draw(st.sampled_from(["none", "dense", "low-rank", "sparse"]))
        dtypes = tuple(draw(st.sampled_from(["f32", "f16", "bf16"])) for _ in range(3))
        ns = [draw(st.integers(1, 5)) for _ in range(M)]
        ks = [draw(st.integers(1, 5)) for _ in range(M)]
        return synth.dimas_artifact(
            rng,
            d=d,
            ns=ns,
            tokens=tokens,
            calibration=calibration,
            aggregation=aggregation,
            threshold=threshold,
            alpha=alpha,
            plan=plan,
            ks=ks,
            rank=draw(st.integers(1, 3)),
            target_samples=draw(st.booleans()),
            dtypes=dtypes,
            direction=draw(st.sampled_from(["decrease", "increase"])),
        )
    return synth.linear_artifact(
        rng,
        d=d,
        M=M,
        tokens=tokens,
        method=method,
        calibration=calibration,
        aggregation=aggregation,
        threshold=threshold,
        alpha=alpha,
    )


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(artifacts(), st.integers(0, 2**32 - 1))
def test_random_artifacts_round_trip_and_apply(a, seed):
    data = encode(a)
    back = decode(data)
    assert back == a
    assert encode(back) == data
    if back.method == "dimas" and back.manifest["map"]["plan"] != "none":
        validate_deep(back)
    s = Steerer(back)
    rng = np.random.default_rng(seed)
    nt = back.tokens[-1] + 1 + int(rng.integers(0, 3))
    H = rng.normal(size=(nt, back.hidden_size)).astype(np.float32)
    m = int(rng.integers(0, back.num_steps))
    out, steered = s.apply(m, H, nt)
    assert out.shape == H.shape and out.dtype == np.float32 and np.isfinite(out).all()
    others = [p for p in range(nt) if p not in steered]
    assert np.array_equal(out[others], H[others])
    out0, steered0 = s.apply(m, H, nt, 0.0)
    assert out0.tobytes() == H.tobytes() and steered0 == steered
