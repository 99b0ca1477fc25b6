"""The steermap .wasm (the same bytes Node and browsers load) embedded in wasmtime via its C ABI:
every conformance case of spec/vectors (spec §10) must behave as recorded."""

from __future__ import annotations

import json
import os
from pathlib import Path

import msgpack
import numpy as np
import pytest

from steermap_wasmtime import DEFAULT_WASM, REPO, SteermapWasm, SteermapWasmError

VECTORS = Path(os.environ.get("STEERMAP_VECTORS", REPO / "spec" / "vectors"))
MANIFEST = VECTORS / "manifest.json"
CASES = json.loads(MANIFEST.read_text())["cases"] if MANIFEST.is_file() else []
DEFAULTS = json.loads(MANIFEST.read_text()).get("defaults", {}) if MANIFEST.is_file() else {}


@pytest.fixture(scope="module")
def wasm() -> SteermapWasm:
    if not DEFAULT_WASM.is_file():
        pytest.fail(f"{DEFAULT_WASM} not found: build it with scripts/build-wasm.sh")
    return SteermapWasm(DEFAULT_WASM)


def test_same_module_as_node_and_web():
    node = REPO / "wasm" / "pkg" / "node" / "steermap_wasm_bg.wasm"
    assert DEFAULT_WASM.read_bytes() == node.read_bytes(), "web and node builds should share one .wasm"


def test_vectors_present():
    assert CASES, f"no conformance vectors at {MANIFEST} (spec §10): generate them first"


def test_error_code_and_imports_stubbed(wasm: SteermapWasm):
    assert wasm.stubbed_imports, "expected wasm-bindgen imports to stub"
    with pytest.raises(SteermapWasmError) as e:
        wasm.load(b"\x01\x02")
    assert e.value.code == "truncated"


@pytest.mark.parametrize("case", CASES, ids=[c["id"] for c in CASES])
def test_conformance_case(wasm: SteermapWasm, case: dict):
    data = (VECTORS / case["artifact"]).read_bytes()
    deep = bool(case.get("deep", False))
    if case["expect"] == "invalid":
        with pytest.raises(SteermapWasmError) as e:
            wasm.load(data, deep=deep)
        assert e.value.code == case["error"], e.value.message
        return
    st = wasm.load(data, deep=deep)
    try:
        if "calls" not in case:
            return
        atol = case.get("atol", DEFAULTS.get("atol", 1e-5))
        rtol = case.get("rtol", DEFAULTS.get("rtol", 1e-4))
        calls = msgpack.unpackb((VECTORS / case["calls"]).read_bytes(), raw=False)
        for i, call in enumerate(calls):
            where = f"call {i} (step {call['step']}, n_tokens {call['n_tokens']}, alpha {call['alpha']})"
            if "error" in call:
                with pytest.raises(SteermapWasmError) as e:
                    st.apply(call["step"], call["hidden"], call["n_tokens"], call["alpha"])
                assert e.value.code == call["error"], f"{where}: {e.value.message}"
                continue
            out, steered = st.apply(call["step"], call["hidden"], call["n_tokens"], call["alpha"])
            got = np.frombuffer(out, "<f4").astype(np.float64)
            exp = np.frombuffer(call["expected"], "<f4").astype(np.float64)
            assert got.shape == exp.shape, where
            with np.errstate(invalid="ignore"):  # §10.3: an infinite expected value matches by equality
                bad = ~((got == exp) | (np.abs(got - exp) <= atol + rtol * np.abs(exp)))
            assert not bad.any(), f"{where}: {int(bad.sum())} elements outside atol={atol} rtol={rtol}"
            assert steered == list(call.get("steered", [])), where
    finally:
        st.release()
