"""Every call of every valid conformance vector, recomputed by the closed-form oracle.

The vectors' expected outputs were written by the Python reference implementation; this
checks them against a second path that shares no code with it (closed_form.py), under the
§10.3 tolerance rule, with the steered set and the error codes compared exactly.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import closed_form  # a sibling module, found through the sys.path entry above

VECTORS = Path(__file__).resolve().parents[2] / "spec" / "vectors"
INDEX = json.loads((VECTORS / "manifest.json").read_text(encoding="utf-8"))
CASES_WITH_CALLS = [c for c in INDEX["cases"] if c["expect"] == "valid" and "calls" in c]


@dataclass
class CaseOutcome:
    calls: int = 0
    error_calls: int = 0
    bit_identical: int = 0  # successful calls whose block equals the stored one byte for byte
    within_tolerance: int = 0  # successful calls that match only under the §10.3 tolerance
    max_abs_difference: float = 0.0
    mismatches: list[str] = field(default_factory=list)


def tolerances(case: dict) -> tuple[float, float]:
    defaults = INDEX.get("defaults", {})
    return case.get("atol", defaults["atol"]), case.get("rtol", defaults["rtol"])


def load_calls(case: dict) -> list[dict]:
    return msgpack.unpackb((VECTORS / case["calls"]).read_bytes(), raw=False)


def matches(got: np.ndarray, expected: np.ndarray, atol: float, rtol: float) -> np.ndarray:
    """§10.3 per element; equal values (also equal infinities, §6.8) always match."""
    got, expected = got.astype(np.float64), expected.astype(np.float64)
    with np.errstate(invalid="ignore"):
        return (got == expected) | (np.abs(got - expected) <= atol + rtol * np.abs(expected))


def check_case(case: dict, oracle=closed_form) -> CaseOutcome:
    """Recomputes every call of one case; ``oracle`` is replaceable for the mutation checks."""
    artifact = oracle.load_artifact(VECTORS / case["artifact"])
    atol, rtol = tolerances(case)
    outcome = CaseOutcome()
    for i, call in enumerate(load_calls(case)):
        outcome.calls += 1
        where = f"{case['id']} call {i} (step {call['step']}, alpha {call['alpha']})"
        try:
            got, steered = oracle.apply(artifact, call["step"], call["hidden"], call["n_tokens"], call.get("alpha"))
        except oracle.CallError as error:
            if error.code != call.get("error"):
                outcome.mismatches.append(
                    f"{where}: oracle raises {error.code}, vector says {call.get('error', 'success')}"
                )
            else:
                outcome.error_calls += 1
            continue
        if "error" in call:
            outcome.mismatches.append(f"{where}: oracle succeeds, vector says {call['error']}")
            continue
        expected = np.frombuffer(call["expected"], dtype="<f4")
        if steered != list(call["steered"]):
            outcome.mismatches.append(f"{where}: steered {steered}, vector {call['steered']}")
        if got.shape != expected.shape:
            outcome.mismatches.append(f"{where}: {got.size} values, vector {expected.size}")
            continue
        if call["alpha"] == 0.0 and expected.tobytes() != call["hidden"]:
            outcome.mismatches.append(f"{where}: alpha 0 but the stored block differs (§6.5)")
        # §6.5 asks for exact bits at α = 0 (and for dimas at α = 1), signed zeros included,
        # which the §10.3 tolerance cannot see.
        exact_bits_required = call["alpha"] == 0.0 or (call["alpha"] == 1.0 and artifact.manifest["method"] == "dimas")
        ok = matches(got, expected, atol, rtol)
        if exact_bits_required and got.tobytes() != expected.tobytes():
            outcome.mismatches.append(f"{where}: not bit-identical, as §6.5 requires")
        elif not ok.all():
            j = int(np.flatnonzero(~ok)[0])
            outcome.mismatches.append(f"{where}: element {j} oracle {got[j]!r}, vector {expected[j]!r}")
        elif got.tobytes() == expected.tobytes():
            outcome.bit_identical += 1
        else:
            outcome.within_tolerance += 1
        finite = np.isfinite(expected)
        if finite.any():
            difference = np.abs(got[finite].astype(np.float64) - expected[finite])
            outcome.max_abs_difference = max(outcome.max_abs_difference, float(difference.max()))
    return outcome


@pytest.mark.parametrize("case", CASES_WITH_CALLS, ids=[c["id"] for c in CASES_WITH_CALLS])
def test_every_call_matches_the_closed_form(case):
    outcome = check_case(case)
    assert not outcome.mismatches, "\n".join(outcome.mismatches)
    assert outcome.calls > 0, f"{case['id']}: empty calls file"


def test_the_vectors_exercise_what_the_oracle_checks():
    """Guards against a vacuous pass: the suite must reach steering, non-steering and every
    §6.1 error code, for every method and aggregation."""
    steered_calls = unsteered_calls = 0
    error_codes, combinations = set(), set()
    for case in CASES_WITH_CALLS:
        manifest = closed_form.load_artifact(VECTORS / case["artifact"]).manifest
        for call in load_calls(case):
            if "error" in call:
                error_codes.add(call["error"])
                continue
            combinations.add((manifest["method"], manifest["gate"]["aggregation"]))
            if call["steered"]:
                steered_calls += 1
            else:
                unsteered_calls += 1
    assert steered_calls >= 100
    assert unsteered_calls >= 30
    assert error_codes == {
        "invalid_alpha",
        "step_out_of_range",
        "hidden_size_mismatch",
        "token_out_of_range",
        "non_finite_input",
    }
    methods = ("dimas", "mean-difference", "regression")
    aggregations = ("per-token", "majority", "token-mean")
    assert combinations >= {(m, a) for m in methods for a in aggregations}


def summary() -> str:
    """``python tests/oracle/test_vectors_closed_form.py`` prints the counts."""
    total = CaseOutcome()
    for case in CASES_WITH_CALLS:
        outcome = check_case(case)
        total.calls += outcome.calls
        total.error_calls += outcome.error_calls
        total.bit_identical += outcome.bit_identical
        total.within_tolerance += outcome.within_tolerance
        total.max_abs_difference = max(total.max_abs_difference, outcome.max_abs_difference)
        total.mismatches += outcome.mismatches
    successful = total.bit_identical + total.within_tolerance
    lines = [
        (
            f"{len(CASES_WITH_CALLS)} cases, {total.calls} calls: {total.error_calls} error "
            f"codes equal; {successful} outputs match, {total.bit_identical} of them "
            f"bit-identical, {total.within_tolerance} within tolerance only "
            f"(max |oracle - vector| {total.max_abs_difference:.3g})"
        ),
        *total.mismatches,
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    print(summary())
