"""Conformance runner (spec §10) for the Python binding: every vector through ``steermap``.

    python -m steermap.conformance spec/vectors

Loads each case's artifact with :func:`steermap.load` (and ``validate(deep=True)`` where the case
asks), replays its calls with :meth:`steermap.Steerer.apply` on a float32 numpy array, steered in
place, and checks the outcome: the error code, or the block (within the case's tolerances) and
the steered tokens. Prints one line per failing case and ``N passed, N failed``; exits 1 on
failure. Needs ``msgpack`` (``pip install steermap[conformance]``).
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass

import numpy as np

from . import Steerer, SteermapError, load


@dataclass
class CaseResult:
    id: str
    ok: bool
    detail: str = ""


def _block(raw: bytes, n_tokens: int, d: int) -> np.ndarray:
    """The call's f32 block; a length that is not whole f32 values can never be n_tokens × d,
    so make sure the length check sees a mismatch (as the Rust runner does)."""
    whole = len(raw) - len(raw) % 4
    hidden = np.frombuffer(raw[:whole], dtype="<f4").astype(np.float32)
    if len(raw) % 4 and n_tokens >= 0 and n_tokens * d == hidden.size:
        hidden = np.append(hidden, np.float32(0.0))
    return hidden


def check_calls(steerer: Steerer, calls: list, atol: float, rtol: float) -> str | None:
    """None if every call behaves as recorded, else the first mismatch."""
    d = steerer.hidden_size
    for i, call in enumerate(calls):
        hidden = _block(call["hidden"], call["n_tokens"], d)
        before = hidden.tobytes()
        try:
            steered = steerer.apply(call["step"], hidden, call["n_tokens"], float(call["alpha"]))
        except SteermapError as e:
            if hidden.tobytes() != before:
                return f"call {i}: block modified on error"
            if e.code == call.get("error"):
                continue
            return f"call {i}: got error {e.code} ({e.message}), expected {call.get('error', 'success')}"
        if "error" in call:
            return f"call {i}: succeeded, expected error {call['error']}"
        expected = np.frombuffer(call["expected"], dtype="<f4").astype(np.float64)
        got = hidden.astype(np.float64)
        if got.shape != expected.shape:
            return f"call {i}: block has {got.size} values, expected {expected.size}"
        # §10.3: an infinite expected value (§6.8) matches the same infinity.
        with np.errstate(invalid="ignore"):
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
        art = load(data)
        if case.get("deep", False):
            art.validate(deep=True)
    except SteermapError as e:
        if case["expect"] == "invalid" and e.code == case.get("error"):
            return CaseResult(cid, True)
        return CaseResult(cid, False, f"got {e.code} ({e.message}), expected {case.get('error', 'valid')}")
    if case["expect"] == "invalid":
        return CaseResult(cid, False, f"loaded, expected {case.get('error')}")
    if "calls" in case:
        import msgpack

        with open(os.path.join(vectors_dir, case["calls"]), "rb") as fh:
            calls = msgpack.unpackb(fh.read(), raw=False)
        atol = case.get("atol", defaults.get("atol", 1e-5))
        rtol = case.get("rtol", defaults.get("rtol", 1e-4))
        problem = check_calls(art.prepare(), calls, atol, rtol)
        if problem:
            return CaseResult(cid, False, problem)
    return CaseResult(cid, True)


def run_vectors(vectors_dir: str) -> list[CaseResult]:
    with open(os.path.join(vectors_dir, "manifest.json"), encoding="utf-8") as fh:
        doc = json.load(fh)
    if doc.get("format") != "steermap-conformance":
        raise ValueError(f"{vectors_dir}/manifest.json is not a steermap conformance manifest")
    defaults = doc.get("defaults", {})
    results = []
    for case in doc["cases"]:
        try:
            results.append(run_case(vectors_dir, case, defaults))
        except Exception as e:  # a runner reports, it does not crash
            results.append(CaseResult(case.get("id", "?"), False, f"runner exception {type(e).__name__}: {e}"))
    return results


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m steermap.conformance VECTORS_DIR", file=sys.stderr)
        return 2
    results = run_vectors(argv[0])
    failed = [r for r in results if not r.ok]
    for r in failed:
        print(f"FAIL {r.id}: {r.detail}")
    print(f"{len(results) - len(failed)} passed, {len(failed)} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
