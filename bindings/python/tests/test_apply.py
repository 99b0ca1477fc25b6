"""apply: in place, batches, dtypes, argument errors."""

from __future__ import annotations

import numpy as np
import pytest
import steermap
from _vectors import artifact_path, blocks, good_calls


def steerer(cid: str) -> steermap.Steerer:
    return steermap.read_file(artifact_path(cid)).prepare()


def test_worked_example_in_place_without_copy(a1):
    s = a1.prepare()
    h = np.array([[2.9, 0.2]], dtype=np.float32)
    ptr = h.ctypes.data
    steered = s.apply(0, h, 1, 0.5)
    assert steered == [0]
    assert h.ctypes.data == ptr
    np.testing.assert_allclose(h, [[1.45, 1.6]], rtol=1e-6)
    quiet = np.array([[-1.0, 0.0]], dtype=np.float32)
    assert s.apply(0, quiet, 1) == []  # default alpha; the gate does not fire
    np.testing.assert_array_equal(quiet, [[-1.0, 0.0]])


def test_a_view_steers_its_parent(a1):
    s = a1.prepare()
    parent = np.zeros((3, 2), dtype=np.float32)
    parent[1] = [2.9, 0.2]
    view = parent[1:2]  # contiguous view into parent
    assert s.apply(0, view, 1, 0.5) == [0]
    np.testing.assert_allclose(parent[1], [1.45, 1.6], rtol=1e-6)
    np.testing.assert_array_equal(parent[[0, 2]], 0.0)


@pytest.mark.parametrize(
    "cid", ["dimas-majority-odd", "regression-token-mean", "mean-difference-per-token", "dimas-many-steps"]
)
def test_recorded_calls(cid):
    s = steerer(cid)
    for c in good_calls(cid):
        h = c["hidden"].copy()
        assert s.apply(c["step"], h, c["n_tokens"], c["alpha"]) == c["steered"]
        np.testing.assert_allclose(h, c["expected"], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("cid", ["dimas-majority-odd", "dimas-noncontiguous-tokens", "regression-token-mean"])
def test_flat_2d_and_batch_agree(cid):
    s = steerer(cid)
    n, bs = blocks(cid, 12, seed=1)
    single = []
    for b in bs:
        x = b.copy()
        single.append((x, s.apply(0, x, n, 0.7)))
        flat = b.copy().reshape(-1)
        assert s.apply(0, flat, n, 0.7) == single[-1][1]
        np.testing.assert_array_equal(flat, x.reshape(-1))
    assert any(st for _, st in single)
    batch = np.stack(bs)
    got = s.apply(0, batch, n, 0.7)
    assert got == [st for _, st in single]
    np.testing.assert_array_equal(batch, np.stack([x for x, _ in single]))


def test_batch_fails_whole_and_names_the_element():
    s = steerer("dimas-majority-odd")
    n, bs = blocks("dimas-majority-odd", 5)
    batch = np.stack(bs)
    batch[3, n - 1, 2] = np.nan  # an unselected token: still §6.1 non_finite_input
    before = batch.copy()
    with pytest.raises(steermap.SteermapError) as e:
        s.apply(0, batch, n, 1.0)
    assert e.value.code == "non_finite_input"
    assert "batch element 3" in e.value.message
    np.testing.assert_array_equal(batch, before)


def test_spec_errors_leave_the_block_unchanged():
    s = steerer("dimas-majority-odd")
    n, (b,) = blocks("dimas-majority-odd", 1)
    cases = [
        (dict(step=0, n_tokens=n, alpha=1.5), "invalid_alpha"),
        (dict(step=0, n_tokens=n, alpha=float("nan")), "invalid_alpha"),
        (dict(step=1, n_tokens=n, alpha=0.5), "step_out_of_range"),
        (dict(step=-1, n_tokens=n, alpha=0.5), "step_out_of_range"),
        (dict(step=2**70, n_tokens=n, alpha=0.5), "step_out_of_range"),
        (dict(step=0, n_tokens=n + 1, alpha=0.5), "hidden_size_mismatch"),
        (dict(step=0, n_tokens=-3, alpha=0.5), "hidden_size_mismatch"),
    ]
    for kw, code in cases:
        for x in (b.copy(), b.copy().reshape(-1), np.stack([b, b])):
            before = x.copy()
            with pytest.raises(steermap.SteermapError) as e:
                s.apply(kw["step"], x, kw["n_tokens"], kw["alpha"])
            assert e.value.code == code, (kw, x.shape)
            np.testing.assert_array_equal(x, before)


def test_wrong_shape_names_the_expected_shape():
    s = steerer("dimas-majority-odd")  # d = 8, tokens 0..4
    with pytest.raises(steermap.SteermapError, match=r"expected \(n_tokens, d\) = \(6, 8\)") as e:
        s.apply(0, np.zeros((8, 6), np.float32), 6)
    assert e.value.code == "hidden_size_mismatch"
    with pytest.raises(steermap.SteermapError) as e:
        s.apply(0, np.zeros((4, 8), np.float32), 4)  # token 4 >= 4
    assert e.value.code == "token_out_of_range"
    # a rank above 3: the §6.1 size check, naming the expected shapes (as the CLI and reference)
    with pytest.raises(steermap.SteermapError, match=r"expected 1 \(flat\), 2 \(n_tokens, d\) = \(6, 8\)") as e:
        s.apply(0, np.zeros((1, 1, 6, 8), np.float32), 6)
    assert e.value.code == "hidden_size_mismatch"


def test_bad_arguments_are_clear_errors_not_copies():
    s = steerer("dimas-majority-odd")
    x = np.zeros((6, 8), np.float64)
    with pytest.raises(TypeError, match="float32.*float64"):
        s.apply(0, x, 6)
    with pytest.raises(TypeError, match=r"numpy.ndarray or a torch CPU tensor.*list"):
        s.apply(0, np.zeros((6, 8), np.float32).tolist(), 6)
    with pytest.raises(TypeError, match="int32"):
        s.apply(0, np.zeros((6, 8), np.int32), 6)
    wide = np.zeros((6, 16), np.float32)
    with pytest.raises(ValueError, match="C-contiguous"):
        s.apply(0, wide[:, ::2], 6)
    with pytest.raises(ValueError, match="C-contiguous"):
        s.apply(0, np.zeros((8, 6), np.float32).T, 6)
    ro = np.zeros((6, 8), np.float32)
    ro.flags.writeable = False
    with pytest.raises(ValueError, match="read-only"):
        s.apply(0, ro, 6)
    with pytest.raises(TypeError, match="step must be an int"):
        s.apply(0.0, np.zeros((6, 8), np.float32), 6)
    with pytest.raises(TypeError, match="n_tokens must be an int"):
        s.apply(0, np.zeros((6, 8), np.float32), "6")
    big_endian = np.zeros((6, 8), ">f4")
    with pytest.raises(TypeError, match="float32"):
        s.apply(0, big_endian, 6)
    a, b = np.ones((6, 8), np.float32), np.ones((6, 8), np.float32)
    assert s.apply(np.int64(0), a, np.int32(6)) == s.apply(0, b, 6)  # numpy integers are ints


def test_alpha_zero_is_bit_exact_and_none_is_the_default():
    s = steerer("dimas-majority-odd")
    n, bs = blocks("dimas-majority-odd", 8, seed=3)
    for b in bs:
        x = b.copy()
        s.apply(0, x, n, 0.0)
        assert x.tobytes() == b.tobytes()
        y, z = b.copy(), b.copy()
        assert s.apply(0, y, n) == s.apply(0, z, n, s.default_alpha)
        assert y.tobytes() == z.tobytes()


def _half_case(dtype):
    s = steerer("dimas-noncontiguous-tokens")
    n, bs = blocks("dimas-noncontiguous-tokens", 6, seed=4)
    x16 = np.stack(bs).astype(dtype)
    wide = x16.astype(np.float32)
    want = s.apply(0, wide, n, 0.6)
    before = x16.copy()
    got = s.apply(0, x16, n, 0.6)
    return got, want, x16, wide, before


def test_float16_is_steered_in_f32_and_written_back():
    got, want, x16, wide, before = _half_case(np.float16)
    assert got == want and any(want)
    np.testing.assert_array_equal(x16, wide.astype(np.float16))  # round to nearest even
    for b, st in enumerate(got):
        rest = [t for t in range(x16.shape[1]) if t not in st]
        assert x16[b, rest].tobytes() == before[b, rest].tobytes()


def test_bfloat16_arrays_from_ml_dtypes():
    ml = pytest.importorskip("ml_dtypes")
    got, want, x16, wide, _ = _half_case(ml.bfloat16)
    assert got == want
    np.testing.assert_array_equal(x16.astype(np.float32), wide.astype(ml.bfloat16).astype(np.float32))


@pytest.mark.parametrize(
    "cid", ["dimas-majority-odd", "dimas-noncontiguous-tokens", "regression-per-token", "mean-difference-majority"]
)
def test_apply_tokens_equals_apply(cid):
    s = steerer(cid)
    T = s.tokens
    n, bs = blocks(cid, 10, seed=5)
    full = np.stack(bs)
    rows = np.ascontiguousarray(full[:, T])
    want = s.apply(0, full, n, 0.8)
    got = s.apply_tokens(0, rows, n, 0.8)
    assert got == want
    np.testing.assert_array_equal(rows, full[:, T])
    one = np.ascontiguousarray(np.stack(bs)[0, T])
    assert s.apply_tokens(0, one, n, 0.8) == want[0]
    np.testing.assert_array_equal(one, full[0, T])


def test_apply_tokens_errors():
    s = steerer("dimas-noncontiguous-tokens")  # tokens [1, 3, 4], d = 8
    rows = np.zeros((3, 8), np.float32)
    with pytest.raises(steermap.SteermapError) as e:
        s.apply_tokens(0, rows, 4)
    assert e.value.code == "token_out_of_range"
    with pytest.raises(steermap.SteermapError) as e:
        s.apply_tokens(0, np.zeros((5, 8), np.float32), 9)
    assert e.value.code == "hidden_size_mismatch"
    bad = np.zeros((2, 3, 8), np.float32)
    bad[1, 2, 5] = np.inf
    with pytest.raises(steermap.SteermapError, match="batch element 1: .*token 4, dim 5") as e:
        s.apply_tokens(0, bad, 9)
    assert e.value.code == "non_finite_input"


def test_agrees_with_the_reference():
    ref = pytest.importorskip("steermap_export.reference")
    for cid in [
        "dimas-majority-odd",
        "dimas-token-mean",
        "regression-majority-increase",
        "mean-difference-token-mean-increase",
        "dimas-platt-threshold-0.3",
    ]:
        path = artifact_path(cid)
        ours, theirs = steermap.read_file(path).prepare(), ref.Steerer(ref.read_file(str(path)))
        n, bs = blocks(cid, 20, seed=6)
        for m in range(ours.num_steps):
            for b in bs:
                out, want_steered = theirs.apply(m, b.copy(), n, 0.5)
                x = b.copy()
                assert ours.apply(m, x, n, 0.5) == list(want_steered)
                np.testing.assert_allclose(x, out, rtol=1e-6, atol=1e-6)
