"""Argument types of the reference ``Steerer.apply`` (binding behaviour, not format).

The table is in docs/python-binding.md ("Argument types"), shared with the native binding, the
CLI and the wasm JS API: a numpy float32 block (float16/bfloat16 widened exactly); anything else
(float64, integers, lists, strings) is a ``TypeError`` naming the expectation, raised before the
§6.1 checks and never a silent conversion; a rank above 2 (one call) is ``hidden_size_mismatch``
naming the expected shapes.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from steermap_export.reference import Artifact, Steerer, SteermapError, builder, decode, encode, synth


def a1() -> Steerer:
    a = Artifact(
        synth.manifest(d=2, M=1, tokens=[0], method="dimas", alpha=0.5),
        builder.gate_tensors(0, [1, 0], [0]) | builder.dimas_tensors(0, [[1, 0], [3, 0]], [[0, 1], [0, 3]]),
    )
    return Steerer(decode(encode(a)))


@pytest.mark.parametrize(
    ("hidden", "needle"),
    [
        (np.array([2.9, 0.2], np.float64), "dtype float64"),
        (np.array([3, 0], np.int32), "dtype int32"),
        (np.array([True, False]), "dtype bool"),
        (np.array(["3", "0"]), "dtype <U1"),
        ([2.9, 0.2], "got list"),
        ([2.9, "0.2"], "got list"),  # used to be numpy's bare ValueError (or a silent parse)
        ("2.9 0.2", "got str"),
        (b"\x00" * 8, "got bytes"),
    ],
)
def test_wrong_types_are_type_errors(hidden, needle):
    s = a1()
    with pytest.raises(TypeError, match="hidden must be a numpy.ndarray of float32") as e:
        s.apply(0, hidden, 1, 0.5)
    assert needle in str(e.value)
    # before the §6.1 checks: an invalid α and step do not hide it
    with pytest.raises(TypeError):
        s.apply(7, hidden, 1, 3.0)


def test_half_precision_is_widened_exactly():
    s = a1()
    want, steered = s.apply(0, np.array([2.875, 0.25], np.float32), 1, 0.5)
    got, steered16 = s.apply(0, np.array([2.875, 0.25], np.float16), 1, 0.5)
    assert steered == steered16 == [0]
    assert got.dtype == np.float32 and got.tobytes() == want.tobytes()
    ml_dtypes = pytest.importorskip("ml_dtypes")
    got, _ = s.apply(0, np.array([2.875, 0.25], ml_dtypes.bfloat16), 1, 0.5)
    assert got.tobytes() == want.tobytes()


def test_rank_and_shape_errors_name_the_expected_shapes():
    s = a1()
    for shape in [(1, 1, 1, 2), (1, 1, 2), (2, 1)]:
        with pytest.raises(SteermapError, match=r"expected \(n_tokens, d\) = \(1, 2\) or flat") as e:
            s.apply(0, np.zeros(shape, np.float32), 1, 0.5)
        assert e.value.code == "hidden_size_mismatch"
    for shape in [(2,), (1, 2)]:
        s.apply(0, np.zeros(shape, np.float32), 1, 0.5)


def test_negative_zero_messages_show_the_literal():
    """Issue 10 item 2: a rejected ``-0`` integer literal is shown as the file wrote it."""
    import copy
    import pickle

    from helpers import VECTORS
    from steermap_export.reference import read_file
    from steermap_export.reference.container import NegativeZero, strict_json_loads

    v = strict_json_loads('{"a":-0,"b":-0.0}')
    assert repr(v["a"]) == "-0" and repr(v["b"]) == "-0.0"
    assert v["a"] == 0.0 and str(v["a"] + 1.0) == "1.0" and json.dumps(v) == '{"a": -0.0, "b": -0.0}'
    assert type(copy.deepcopy(v["a"])) is NegativeZero and repr(pickle.loads(pickle.dumps(v["a"]))) == "-0"
    with pytest.raises(SteermapError, match=r"got \[-0\]"):
        read_file(VECTORS / "cases" / "bad-type-tokens-negative-zero.steer.safetensors")
    with pytest.raises(SteermapError, match=r"got -0\.0"):
        read_file(VECTORS / "cases" / "bad-type-hidden-size-negative-zero-float.steer.safetensors")
