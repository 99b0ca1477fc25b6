"""Runtime semantics of spec §6 and the Appendix A worked examples."""

from __future__ import annotations

import math

import numpy as np
import pytest

from steermap_export.reference import Artifact, Steerer, SteermapError, builder, decode, encode, synth


def man(**kw):
    base = dict(d=2, M=1, tokens=[0], method="dimas")
    base.update(kw)
    return synth.manifest(**base)


def a1() -> Steerer:
    a = Artifact(
        man(alpha=0.5),
        builder.gate_tensors(0, [1, 0], [0]) | builder.dimas_tensors(0, [[1, 0], [3, 0]], [[0, 1], [0, 3]]),
    )
    return Steerer(decode(encode(a)))


def err(fn, *a) -> str:
    with pytest.raises(SteermapError) as ei:
        fn(*a)
    return ei.value.code


def test_appendix_a1():
    s = a1()
    out, steered = s.apply(0, np.array([2.9, 0.2], np.float32), 1, 0.5)
    assert steered == [0]
    assert np.allclose(out, [[1.45, 1.6]], atol=1e-6)
    out, steered = s.apply(0, np.array([-1, 0], np.float32), 1)
    assert steered == [] and np.array_equal(out, [[-1, 0]])


def test_appendix_a2_majority():
    a = Artifact(
        man(tokens=[0, 1, 2], method="mean-difference", aggregation="majority"),
        builder.gate_tensors(0, [1, 0], [0]) | builder.mean_difference_tensors(0, [0, 1]),
    )
    s = Steerer(a)
    assert s.apply(0, np.array([[1, 0], [-1, 0], [1, 0]], np.float32), 3, 1.0)[1] == [0, 1, 2]
    assert s.apply(0, np.array([[-1, 0], [1, 0], [-1, 0]], np.float32), 3, 1.0)[1] == []


def test_appendix_a3_regression():
    a = Artifact(
        man(method="regression"), builder.gate_tensors(0, [1, 0], [0]) | builder.regression_tensors(0, [0, 2], [1], [0])
    )
    out, steered = Steerer(a).apply(0, np.array([5, 1], np.float32), 1, 1.0)
    assert steered == [0] and np.array_equal(out, [[5, -0.5]])
    assert float(np.dot([0, 2], out[0]) + 1) == 0.0  # ŝ(H) = s*


def test_appendix_a4_platt():
    a = Artifact(
        man(method="mean-difference", calibration="platt"),
        builder.gate_tensors(0, [1, 0], [0], platt=(-2, 0.5)) | builder.mean_difference_tensors(0, [0, 1]),
    )
    s = Steerer(a)
    assert s.apply(0, np.array([0.3, 0], np.float32), 1, 1.0)[1] == [0]
    assert s.apply(0, np.array([0.2, 0], np.float32), 1, 1.0)[1] == []


def test_platt_threshold_changes_decision():
    for t, fires in ((0.5, False), (0.3, True)):
        a = Artifact(
            man(method="mean-difference", calibration="platt", threshold=t),
            builder.gate_tensors(0, [1, 0], [0], platt=(-1, 0.5)) | builder.mean_difference_tensors(0, [0, 1]),
        )
        # A·s + B = 0.2: not < 0 (t=0.5) but < ln(1/0.3 - 1) = 0.847 (t=0.3)
        assert bool(Steerer(a).apply(0, np.array([0.3, 0], np.float32), 1)[1]) is fires


def test_section_6_1_rules_and_order():
    s = a1()
    H = np.array([2.9, 0.2], np.float32)
    for alpha in (-0.1, 1.5, math.nan, math.inf, -math.inf):
        assert err(s.apply, 0, H, 1, alpha) == "invalid_alpha"
    assert err(s.apply, 1, H, 1, 0.5) == "step_out_of_range"
    assert err(s.apply, -1, H, 1, 0.5) == "step_out_of_range"
    assert err(s.apply, 0, H, 2, 0.5) == "hidden_size_mismatch"
    assert err(s.apply, 0, H[:1], 1, 0.5) == "hidden_size_mismatch"
    assert err(s.apply, 0, H, (1 << 63) + 1, 0.5) == "hidden_size_mismatch"
    assert err(s.apply, 0, np.zeros(0, np.float32), 0, 0.5) == "token_out_of_range"
    for v in (math.nan, math.inf, -math.inf):
        assert err(s.apply, 0, np.array([v, 0], np.float32), 1, 0.5) == "non_finite_input"
    # order
    assert err(s.apply, 5, H[:1], 7, 9.0) == "invalid_alpha"
    assert err(s.apply, 5, H[:1], 7, 0.5) == "step_out_of_range"
    assert err(s.apply, 0, np.array([math.nan], np.float32), 0, 0.5) == "hidden_size_mismatch"
    assert err(s.apply, 0, np.zeros(0, np.float32), 0, 0.5) == "token_out_of_range"


def test_nan_in_unselected_token_is_rejected_and_input_untouched():
    a = Artifact(
        man(tokens=[0]),
        builder.gate_tensors(0, [1, 0], [0]) | builder.dimas_tensors(0, [[1, 0], [3, 0]], [[0, 1], [0, 3]]),
    )
    s = Steerer(a)
    H = np.array([[2.9, 0.2], [np.nan, 0]], np.float32)
    before = H.copy()
    assert err(s.apply, 0, H, 2, 0.5) == "non_finite_input"
    assert np.array_equal(before, H, equal_nan=True)


def test_never_mutates_and_shapes():
    s = a1()
    H = np.array([2.9, 0.2], np.float32)
    out, _ = s.apply(0, H, 1, 1.0)
    assert np.array_equal(H, np.array([2.9, 0.2], np.float32)) and out.shape == (1, 2) and out.dtype == np.float32
    out2, _ = s.apply(0, H.reshape(1, 2), 1, 1.0)
    assert np.array_equal(out, out2)
    assert np.array_equal(out[0], [0, 3])  # α = 1: exactly y


def test_alpha_zero_bit_exact_with_signed_zero():
    a = Artifact(
        man(method="mean-difference"), builder.gate_tensors(0, [1, 0], [0]) | builder.mean_difference_tensors(0, [0, 1])
    )
    H = np.array([1.0, -0.0], np.float32)
    out, steered = Steerer(a).apply(0, H, 1, 0.0)
    assert steered == [0] and out.tobytes() == H.tobytes()


def test_alpha_one_dimas_exact_with_negative_zero_image():
    a = Artifact(man(), builder.gate_tensors(0, [1, 0], [0]) | builder.dimas_tensors(0, [[1, 0]], [[-0.0, 1e-40]]))
    out, _ = Steerer(a).apply(0, np.array([2.0, 5.0], np.float32), 1, 1.0)
    assert out.tobytes() == np.array([-0.0, 1e-40], np.float32).tobytes()


def test_nearest_neighbour_tie_lowest_index():
    a = Artifact(
        man(),
        builder.gate_tensors(0, [1, 0], [0])
        | builder.dimas_tensors(0, [[3, 0], [1, 0], [1, 0]], [[0, 3], [0, 1], [0, 2]]),
    )
    out, _ = Steerer(a).apply(0, np.array([1.0, 0.0], np.float32), 1, 1.0)
    assert np.array_equal(out[0], [0, 1])
    # equidistant distinct rows: lowest index too
    a = Artifact(
        man(), builder.gate_tensors(0, [1, 0], [0]) | builder.dimas_tensors(0, [[3, 0], [1, 0]], [[0, 3], [0, 1]])
    )
    out, _ = Steerer(a).apply(0, np.array([2.0, 0.0], np.float32), 1, 1.0)
    assert np.array_equal(out[0], [0, 3])


def test_regression_token_mean_uses_one_delta():
    a = Artifact(
        man(tokens=[0, 1], method="regression", aggregation="token-mean"),
        builder.gate_tensors(0, [1, 0], [0]) | builder.regression_tensors(0, [0, 2], [1], [0]),
    )
    H = np.array([[5, 1], [3, 3]], np.float32)
    out, steered = Steerer(a).apply(0, H, 2, 1.0)
    assert steered == [0, 1]
    delta = out - H
    assert np.allclose(delta[0], delta[1])
    # ŝ(h̄) = 2*2 + 1 = 5 -> δ = -5 * (0, 2) / 4
    assert np.allclose(delta[0], [0, -2.5])


def test_token_mean_and_untouched_tokens():
    a = Artifact(
        man(tokens=[1, 3], method="mean-difference", aggregation="token-mean"),
        builder.gate_tensors(0, [1, 0], [0]) | builder.mean_difference_tensors(0, [0, 1]),
    )
    H = np.array([[9, 9], [3, 0], [9, 9], [-1, 0], [9, 9]], np.float32)  # mean s = 1 > 0, token 3 alone wouldn't fire
    out, steered = Steerer(a).apply(0, H, 5, 0.5)
    assert steered == [1, 3]
    assert np.array_equal(out[[0, 2, 4]], H[[0, 2, 4]])
    assert np.allclose(out[[1, 3], 1], [0.5, 0.5])


def test_majority_half_is_not_enough():
    a = Artifact(
        man(tokens=[0, 1, 2, 3], method="mean-difference", aggregation="majority"),
        builder.gate_tensors(0, [1, 0], [0]) | builder.mean_difference_tensors(0, [0, 1]),
    )
    s = Steerer(a)
    H = np.array([[1, 0], [1, 0], [-1, 0], [-1, 0]], np.float32)
    assert s.apply(0, H, 4, 1.0)[1] == []
    H[2, 0] = 1
    assert s.apply(0, H, 4, 1.0)[1] == [0, 1, 2, 3]


def test_default_alpha_and_gate_none_strict():
    a = Artifact(
        man(method="mean-difference", alpha=0.25),
        builder.gate_tensors(0, [1, 0], [0]) | builder.mean_difference_tensors(0, [0, 4]),
    )
    s = Steerer(a)
    out, steered = s.apply(0, np.array([0.5, 0], np.float32), 1)
    assert np.allclose(out, [[0.5, 1.0]])
    assert s.apply(0, np.array([0.0, 0], np.float32), 1)[1] == []  # s = 0 does not fire


def test_half_precision_sources_are_used_as_converted():
    """The nearest-neighbour search runs on the stored (rounded) bf16 sources, not on the values
    before conversion: the query is nearer source 0 before rounding and source 1 after."""
    src = np.array([[1.0035, 0.0], [1.0195, 0.0]], np.float32)  # bf16 (spacing 2^-7 at 1): 1.0, 1.015625
    img = np.array([[-7.0, 0.0], [7.0, 0.0]], np.float32)
    a = Artifact(
        man(method="dimas", half=True),
        builder.gate_tensors(0, [0, 0], [1]) | builder.dimas_tensors(0, src, img, dtype="bf16"),
    )
    back = decode(encode(a))
    np.testing.assert_array_equal(back.f32("steps.0.source")[:, 0], [1.0, 1.015625])
    h = np.array([[1.0105, 0.0]], np.float32)
    assert np.abs(src - h).sum(1).argmin() == 0  # before rounding: source 0
    out, steered = Steerer(back).apply(0, h, 1, 1.0)
    assert steered == [0]
    np.testing.assert_array_equal(out[0], [7.0, 0.0])  # after rounding: source 1's image
