"""Random mutations of valid files raise SteermapError, never another exception."""

from __future__ import annotations

import json

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from helpers import VECTORS
from steermap_export.reference import Steerer, SteermapError, decode, validate_deep

_INDEX = json.loads((VECTORS / "manifest.json").read_text())
SEEDS = [(VECTORS / c["artifact"]).read_bytes() for c in _INDEX["cases"] if c["expect"] == "valid"][:12]


def load(data: bytes) -> None:
    try:
        a = decode(data)
        validate_deep(a)
        s = Steerer(a)
        nt = a.tokens[-1] + 1
        s.apply(0, np.zeros(nt * a.hidden_size, np.float32), nt, 0.5)
    except SteermapError:
        pass


mutation = st.one_of(
    st.tuples(st.just("flip"), st.integers(0, 10**6), st.integers(1, 255)),
    st.tuples(st.just("set"), st.integers(0, 10**6), st.integers(0, 255)),
    st.tuples(st.just("truncate"), st.integers(0, 10**6), st.just(0)),
    st.tuples(st.just("insert"), st.integers(0, 10**6), st.integers(0, 255)),
    st.tuples(st.just("delete"), st.integers(0, 10**6), st.just(0)),
    st.tuples(st.just("header_char"), st.integers(0, 10**6), st.sampled_from(b'{}[]":,.-+eE0123456789 \\ntfn')),
)


def mutate(data: bytes, ops) -> bytes:
    b = bytearray(data)
    for kind, pos, val in ops:
        if not b:
            break
        if kind == "header_char":
            n = int.from_bytes(b[:8], "little") if len(b) >= 8 else 0
            if len(b) > 8 and n:
                i = 8 + pos % min(n, len(b) - 8)
                b[i] = val
            continue
        i = pos % len(b)
        if kind == "flip":
            b[i] ^= val
        elif kind == "set":
            b[i] = val
        elif kind == "truncate":
            del b[i:]
        elif kind == "insert":
            b.insert(i, val)
        elif kind == "delete":
            del b[i]
    return bytes(b)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, len(SEEDS) - 1), st.lists(mutation, min_size=1, max_size=4))
def test_mutations_only_raise_steermap_error(seed, ops):
    load(mutate(SEEDS[seed], ops))


def manifest_variants():
    return st.recursive(
        st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats(allow_nan=False) | st.text(max_size=5),
        lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=5), c, max_size=3),
        max_leaves=8,
    )


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, len(SEEDS) - 1), st.data())
def test_manifest_field_mutations_only_raise_steermap_error(seed, data):
    from steermap_export.reference.codec import encode_unchecked

    a = decode(SEEDS[seed])
    man = json.loads(json.dumps(a.manifest))
    paths = []

    def walk(o, p):
        if isinstance(o, dict):
            for k, v in o.items():
                paths.append(p + [k])
                walk(v, p + [k])

    walk(man, [])
    path = data.draw(st.sampled_from(paths))
    obj = man
    for k in path[:-1]:
        obj = obj[k]
    if data.draw(st.booleans()):
        del obj[path[-1]]
    else:
        obj[path[-1]] = data.draw(manifest_variants())
    try:
        blob = encode_unchecked(man, a.tensors)
    except SteermapError:
        return
    load(blob)
