"""spec/manifest.schema.json agrees with the reference on manifests."""

from __future__ import annotations

import copy
import json

import jsonschema
import pytest

from helpers import REPO_ROOT as ROOT
from helpers import VECTORS
from steermap_export.reference.container import parse_container, strict_json_loads

SCHEMA = json.loads((ROOT / "spec" / "manifest.schema.json").read_text())
VALIDATOR = jsonschema.Draft202012Validator(SCHEMA)
INDEX = json.loads((VECTORS / "manifest.json").read_text())


def manifests(expect):
    for c in INDEX["cases"]:
        if c["expect"] == expect:
            try:
                md = parse_container((VECTORS / c["artifact"]).read_bytes()).metadata
                m = strict_json_loads(md["steermap"])  # non-JSON manifests cannot reach a schema
            except Exception:
                continue
            yield c, m


def test_schema_is_valid_2020_12():
    jsonschema.Draft202012Validator.check_schema(SCHEMA)
    assert SCHEMA["$schema"] == "https://json-schema.org/draft/2020-12/schema"


def test_every_valid_vector_manifest_validates():
    n = 0
    for c, m in manifests("valid"):
        errors = list(VALIDATOR.iter_errors(m))
        assert not errors, (c["id"], errors[0].message)
        n += 1
    assert n >= 25


# invalid vectors whose defect the schema can express (manifest-level, single-field rules)
SCHEMA_EXPRESSIBLE = {"invalid_manifest", "unsupported_format", "unsupported_version", "unsupported_feature"}
NOT_EXPRESSIBLE = {
    "bad-value-q-order",  # cross-field
    "bad-value-tokens-decreasing",  # ordering
    "bad-type-hidden-size-float",  # JSON Schema treats 4.0 as an integer
    "bad-type-hidden-size-exponent",
    # JSON Schema's "integer" accepts -0 / -0.0 (the value 0); §2.4 rejects the literal
    "bad-type-tokens-negative-zero",
    "bad-type-layer-negative-zero",
    "bad-type-hidden-size-negative-zero-float",
}


def test_invalid_vector_manifests_fail_schema():
    checked = 0
    for c, m in manifests("invalid"):
        if c["id"] in NOT_EXPRESSIBLE:
            continue
        if c["error"] in SCHEMA_EXPRESSIBLE or (c["error"] == "invalid_value" and c["clause"] == "3.4"):
            assert not VALIDATOR.is_valid(m), c["id"]
            checked += 1
    assert checked >= 40


def base_manifest():
    for c, m in manifests("valid"):
        if c["id"] == "dimas-decrease-per-token":
            return m
    raise AssertionError


@pytest.mark.parametrize(
    "path,value",
    [
        (("alpha",), 1.5),
        (("feature", "tau"), 0.7),
        (("gate", "threshold"), 0),
        (("method",), "ot"),
        (("format_version",), "2.0"),
        (("requires",), ["x"]),
        (("target", "tokens"), []),
        (("target", "hidden_size"), "8"),
        (("target", "policy_id"), ""),
        (("map", "plan"), "dense"),  # target_samples is false
    ],
)
def test_schema_rejects(path, value):
    m = copy.deepcopy(base_manifest())
    obj = m
    for k in path[:-1]:
        obj = obj[k]
    obj[path[-1]] = value
    assert not VALIDATOR.is_valid(m)


def test_schema_allows_unknown_fields_and_linear_map():
    m = copy.deepcopy(base_manifest())
    m["x"] = 1
    m["target"]["y"] = [1]
    assert VALIDATOR.is_valid(m)
    m["method"] = "regression"
    m["map"] = "anything"
    assert VALIDATOR.is_valid(m)
    del m["map"]
    assert VALIDATOR.is_valid(m)
    m["method"] = "dimas"
    assert not VALIDATOR.is_valid(m)
