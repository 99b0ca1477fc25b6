"""Conformance runner (spec §10).

    python -m steermap_export.reference.conformance spec/vectors

Prints one line per failing case and a final line ``N passed, N failed``; exits 1 on failure.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass

import msgpack
import numpy as np

from .apply import Steerer
from .codec import decode
from .deep import validate_deep
from .errors import SteermapError


@dataclass
class CaseResult:
    id: str
    ok: bool
    detail: str = ""


def load_index(vectors_dir: str) -> dict:
    with open(os.path.join(vectors_dir, "manifest.json"), encoding="utf-8") as fh:
        doc = json.load(fh)
    if doc.get("format") != "steermap-conformance":
        raise ValueError("not a steermap conformance manifest")
    return doc


def _check_calls(steerer: Steerer, calls: list, atol: float, rtol: float) -> str | None:
    """None if every call behaves as recorded, else a description of the first mismatch."""
    for i, call in enumerate(calls):
        raw = call["hidden"]
        if len(raw) % 4:
            # §10.2: not whole f32s, which counts as a length != n_tokens * d; hand the call on with
            # a length that is also != n_tokens * d so that the §6.1 checks still run in order.
            count = len(raw) // 4
            if count == call["n_tokens"] * steerer.d:
                count += 1
            hidden = np.zeros(count, "<f4")
            hidden[: len(raw) // 4] = np.frombuffer(raw[: 4 * (len(raw) // 4)], "<f4")
        else:
            hidden = np.frombuffer(raw, dtype="<f4").copy()
        before = hidden.tobytes()
        try:
            out, steered = steerer.apply(call["step"], hidden, call["n_tokens"], call["alpha"])
        except SteermapError as e:
            if hidden.tobytes() != before:
                return f"call {i}: block modified on error"
            if "error" in call and e.code == call["error"]:
                continue
            return f"call {i}: got error {e.code}, expected {call.get('error', 'success')}"
        if hidden.tobytes() != before:
            return f"call {i}: input block was mutated"
        if "error" in call:
            return f"call {i}: succeeded, expected error {call['error']}"
        expected = np.frombuffer(call["expected"], dtype="<f4").astype(np.float64)
        got = np.asarray(out, dtype=np.float32).reshape(-1).astype(np.float64)
        if got.shape != expected.shape:
            return f"call {i}: output has {got.size} values, expected {expected.size}"
        with np.errstate(invalid="ignore"):  # §10.3: an infinite expected value matches by equality
            bad = ~((got == expected) | (np.abs(got - expected) <= atol + rtol * np.abs(expected)))
        if bad.any():
            j = int(np.flatnonzero(bad)[0])
            return f"call {i}: element {j} is {got[j]!r}, expected {expected[j]!r}"
        if list(steered) != list(call["steered"]):
            return f"call {i}: steered {list(steered)}, expected {list(call['steered'])}"
    return None


def run_case(vectors_dir: str, case: dict, defaults: dict) -> CaseResult:
    cid = case["id"]
    with open(os.path.join(vectors_dir, case["artifact"]), "rb") as fh:
        data = fh.read()
    try:
        art = decode(data)
        if case.get("deep", False):
            validate_deep(art)
    except SteermapError as e:
        if case["expect"] == "invalid" and e.code == case["error"]:
            return CaseResult(cid, True)
        want = case.get("error", "valid")
        return CaseResult(cid, False, f"got {e.code} ({e.message}), expected {want}")
    if case["expect"] == "invalid":
        return CaseResult(cid, False, f"loaded, expected {case['error']}")
    if "calls" in case:
        with open(os.path.join(vectors_dir, case["calls"]), "rb") as fh:
            calls = msgpack.unpackb(fh.read(), raw=False)
        atol = case.get("atol", defaults.get("atol", 1e-5))
        rtol = case.get("rtol", defaults.get("rtol", 1e-4))
        problem = _check_calls(Steerer(art), calls, atol, rtol)
        if problem:
            return CaseResult(cid, False, problem)
    return CaseResult(cid, True)


def run_vectors(vectors_dir: str) -> list[CaseResult]:
    doc = load_index(vectors_dir)
    defaults = doc.get("defaults", {})
    results = []
    for case in doc["cases"]:
        try:
            results.append(run_case(vectors_dir, case, defaults))
        except Exception as e:  # a runner must report, not crash
            results.append(CaseResult(case.get("id", "?"), False, f"runner exception {type(e).__name__}: {e}"))
    return results


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m steermap_export.reference.conformance VECTORS_DIR", file=sys.stderr)
        return 2
    results = run_vectors(argv[0])
    failed = [r for r in results if not r.ok]
    for r in failed:
        print(f"FAIL {r.id}: {r.detail}")
    print(f"{len(results) - len(failed)} passed, {len(failed)} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
