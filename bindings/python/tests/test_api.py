"""Reading, the manifest, validation, errors."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import steermap
from _vectors import VECTORS, artifact_path, vector_cases


def test_read_file_and_load_give_the_same_artifact():
    path = artifact_path("dimas-majority-odd")
    a, b = steermap.read_file(path), steermap.load(path.read_bytes())
    assert a.manifest == b.manifest
    assert a.to_bytes() == b.to_bytes()
    assert steermap.read_file(str(path)).manifest_json() == a.manifest_json()
    assert (a.hidden_size, a.num_steps, a.tokens, a.method) == (8, 1, [0, 1, 2, 3, 4], "dimas")


def test_load_accepts_bytes_like_and_rejects_others():
    data = artifact_path("appendix-a1-dimas").read_bytes()
    for form in (data, bytearray(data), memoryview(data)):
        assert steermap.load(form).hidden_size == 2
    with pytest.raises(TypeError, match="bytes"):
        steermap.load(12)


def test_manifest_is_a_fresh_dict_of_the_canonical_json(a1):
    man = a1.manifest
    assert isinstance(man, dict)
    assert man == json.loads(a1.manifest_json())
    assert man["target"]["hidden_size"] == a1.hidden_size == 2
    assert man["alpha"] == a1.default_alpha == 0.5
    man["alpha"] = 0.9
    assert a1.manifest["alpha"] == 0.5


def test_manifest_agrees_with_the_reference():
    ref = pytest.importorskip("steermap_export.reference")
    path = artifact_path("regression-token-mean")
    ours, theirs = steermap.read_file(path).manifest, ref.read_file(str(path)).manifest
    for key in ("format", "method", "alpha", "target", "gate"):
        assert ours[key] == theirs[key], key


def test_validate_deep():
    ok = steermap.read_file(artifact_path("dimas-dense-plan-deep"))
    ok.validate()
    ok.validate(deep=True)
    bad = next(c for c in vector_cases() if c["expect"] == "invalid" and c.get("error") == "image_mismatch")
    art = steermap.read_file(VECTORS / bad["artifact"])  # loads: the images are checked only deeply
    art.validate(deep=False)
    with pytest.raises(steermap.SteermapError) as e:
        art.validate(deep=True)
    assert e.value.code == "image_mismatch"


@pytest.mark.parametrize(
    "c",
    [c for c in vector_cases() if c["expect"] == "invalid" and not c.get("deep")],
    ids=lambda c: c["id"],
)
def test_invalid_vectors_raise_their_spec_code(c):
    with pytest.raises(steermap.SteermapError) as e:
        steermap.read_file(VECTORS / c["artifact"])
    assert e.value.code == c["error"]
    assert e.value.code in steermap.ERROR_CODES
    assert str(e.value) == f"{e.value.code}: {e.value.message}"
    assert e.value.message


def test_unreadable_file_is_io(tmp_path):
    with pytest.raises(steermap.SteermapError) as e:
        steermap.read_file(tmp_path / "missing.steer.safetensors")
    assert e.value.code == "io"
    assert "missing.steer.safetensors" in e.value.message


def test_error_is_an_exception_that_pickles():
    e = steermap.SteermapError("shape_mismatch", "steps.0.source: expected [n, 4]")
    assert isinstance(e, Exception)
    back = pickle.loads(pickle.dumps(e))
    assert (back.code, back.message, str(back)) == (e.code, e.message, str(e))


def test_error_codes_are_the_spec_table():
    spec = (VECTORS.parent / "SPEC.md").read_text()
    assert len(steermap.ERROR_CODES) >= 21
    for code in steermap.ERROR_CODES:
        assert f"`{code}`" in spec


def test_prepare_and_constructor(a1):
    for s in (a1.prepare(), steermap.Steerer(a1)):
        assert (s.hidden_size, s.num_steps, s.tokens, s.default_alpha) == (2, 1, [0], 0.5)
        assert s.manifest == a1.manifest
        assert s.artifact.manifest == a1.manifest
        assert "Steerer" in repr(s)


def test_typing_files_are_shipped():
    from importlib.resources import files

    pkg = files("steermap")
    assert pkg.joinpath("py.typed").is_file()
    assert pkg.joinpath("_native.pyi").is_file()
    assert np  # numpy is the binding's one dependency
