"""F16/BF16 conversions are exact; BF16 rounding is nearest-even."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from steermap_export.reference import Artifact, builder, decode, encode, synth
from steermap_export.reference.halfprec import BF16Array, bf16_bits_to_f32, f32_to_bf16_bits, to_half


def test_bf16_all_patterns_round_trip():
    bits = np.arange(1 << 16, dtype=np.uint32).astype(np.uint16)
    f = bf16_bits_to_f32(bits)
    assert np.array_equal(f.view(np.uint32) >> 16, bits.astype(np.uint32))
    assert np.array_equal(f.view(np.uint32) & 0xFFFF, np.zeros_like(bits, dtype=np.uint32))
    finite = ~np.isnan(f)
    assert np.array_equal(f32_to_bf16_bits(f)[finite], bits[finite])
    assert np.isnan(bf16_bits_to_f32(f32_to_bf16_bits(f[~finite]))).all()


def test_f16_all_patterns_exact_through_the_reference():
    """Every finite f16 bit pattern survives the reference's f16 path exactly: ``to_half`` (storage),
    the container encoder/decoder, and ``Artifact.f32`` (the value the runtime computes with),
    against numpy's IEEE binary16 conversion; -0.0 and subnormals included."""
    bits = np.arange(1 << 16, dtype=np.uint32).astype(np.uint16)
    h = bits.view(np.float16)
    fin = np.isfinite(h)
    vals = h[fin].astype(np.float32)  # numpy: exact binary16 -> binary32
    assert np.array_equal(to_half(vals, "f16").view(np.uint16), bits[fin])
    src = vals.reshape(-1, 2)
    man = synth.manifest(d=2, M=1, tokens=[0], method="dimas", half=True)
    a = Artifact(man, builder.gate_tensors(0, [0, 0], [1]) | builder.dimas_tensors(0, src, src[::-1], dtype="f16"))
    back = decode(encode(a))
    assert np.array_equal(np.asarray(back.tensors["steps.0.source"]).view(np.uint16).reshape(-1), bits[fin])
    assert np.array_equal(back.f32("steps.0.source").reshape(-1).view(np.uint32), vals.view(np.uint32))
    assert np.array_equal(back.f32("steps.0.image").view(np.uint32), src[::-1].view(np.uint32))


def test_bf16_round_to_nearest_even():
    one = np.float32(1.0).view(np.uint32)
    cases = {
        one + 0x8000: 0x3F80,  # tie, even below
        one + 0x18000: 0x3F82,  # tie, odd below -> up
        one + 0x8001: 0x3F81,  # above half -> up
        one + 0x7FFF: 0x3F80,  # below half -> down
    }
    for u, want in cases.items():
        x = np.array([u], np.uint32).view(np.float32)
        assert int(f32_to_bf16_bits(x)[0]) == want
    assert int(f32_to_bf16_bits(np.array([np.finfo(np.float32).max]))[0]) == 0x7F80  # rounds to +inf
    assert int(f32_to_bf16_bits(np.array([-0.0], np.float32))[0]) == 0x8000


@settings(max_examples=300, deadline=None)
@given(st.floats(width=32, allow_nan=False, allow_infinity=False))
def test_bf16_rounding_is_nearest(x):
    b = BF16Array.from_float32(np.array([x], np.float32))
    y = float(b.to_float32()[0])
    if not np.isfinite(y):
        return
    u = int(b.bits[0])
    neighbours = [float(bf16_bits_to_f32(np.array([v], np.uint16))[0]) for v in (u - 1, u + 1) if 0 <= v < 0x10000]
    for nb in neighbours:
        if np.isfinite(nb):
            assert abs(y - x) <= abs(nb - x)
