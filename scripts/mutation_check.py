#!/usr/bin/env python3
"""Mutation check: does the test suite fail for each deliberate fault, in each implementation?

    .venv/bin/python scripts/mutation_check.py [--only ID ...] [--keep]

For every fault below the script edits a throw-away git worktree of HEAD (the working tree is
never touched), runs the part of the test suite that guards that implementation, and reports
whether the suite failed ("caught") or passed ("MISSED"). A baseline run without any fault must
pass first, so a "caught" cannot come from a suite that fails anyway. Exit status 1 if any
fault was missed or the baseline failed.

Faults (issue 16): flip a gate comparison, drop the Platt offset, change the nearest-neighbour
tie rule, off-by-one on the step index, steer an unselected token — each in the Rust core and in
the Python reference — and swap the transport direction in the fitter.

Rust faults run `cargo test -p steermap` (unit, spec examples, edge cases, all vectors) in a
separate target directory (target/mutation), so the main build is not invalidated; the first
build there takes a few minutes. Python faults run the reference's tests, the conformance run
over spec/vectors and the hand-derived worked examples; the fitter fault runs test_fit.py.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PY = REPO / ".venv" / "bin" / "python"


@dataclass(frozen=True)
class Fault:
    id: str
    implementation: str  # rust | python | fitter
    description: str
    edits: tuple[tuple[str, str, str], ...]  # (file, exact original text, replacement); all occurrences


RUNTIME = "core/src/runtime.rs"
NN = "core/src/nn.rs"
APPLY = "python-export/steermap_export/reference/apply.py"
METHODS = "python-export/steermap_export/fit/methods.py"

FAULTS = [
    Fault(
        "rust-gate-flip",
        "rust",
        "gate fires when s <= 0 instead of s > 0",
        ((RUNTIME, "Calibration::None => s > 0.0,", "Calibration::None => s <= 0.0,"),),
    ),
    Fault(
        "rust-platt-offset",
        "rust",
        "Platt calibration drops B (A*s instead of A*s + B)",
        (
            (
                RUNTIME,
                "step.platt.0 * s + step.platt.1 < self.platt_boundary",
                "step.platt.0 * s < self.platt_boundary",
            ),
        ),
    ),
    Fault(
        "rust-tie-rule",
        "rust",
        "nearest-neighbour ties go to the highest index",
        (
            (NN, "if best.is_none_or(|(_, b)| dist < b) {", "if best.is_none_or(|(_, b)| dist <= b) {"),
            (NN, "if dist < best_d || (dist == best_d && i < best_i) {", "if dist <= best_d {"),
        ),
    ),
    Fault(
        "rust-step-off-by-one",
        "rust",
        "apply uses the map of step m-1",
        (
            (
                RUNTIME,
                "let Some(st) = self.steps.get(step) else {",
                "let Some(st) = self.steps.get(step.saturating_sub(1)) else {",
            ),
        ),
    ),
    Fault(
        "rust-unselected-token",
        "rust",
        "DiMaS writes the token after the selected one",
        (
            (
                RUNTIME,
                "let Some(h) = hidden.get_mut(p * d..(p + 1) * d) else {",
                "let Some(h) = hidden.get_mut((p + 1) * d..(p + 2) * d) else {",
            ),
        ),
    ),
    Fault(
        "python-gate-flip",
        "python",
        "gate fires when s <= 0 instead of s > 0",
        ((APPLY, "        return v > 0.0\n", "        return v <= 0.0\n"),),
    ),
    Fault(
        "python-platt-offset",
        "python",
        "Platt calibration drops B",
        ((APPLY, "            return st.A * s + st.B\n", "            return st.A * s\n"),),
    ),
    Fault(
        "python-tie-rule",
        "python",
        "nearest-neighbour ties go to the highest index",
        ((APPLY, "        return int(np.argmin(d2))\n", "        return len(d2) - 1 - int(np.argmin(d2[::-1]))\n"),),
    ),
    Fault(
        "python-step-off-by-one",
        "python",
        "apply uses the map of step m-1",
        (
            (
                APPLY,
                "    def _step(self, m: int) -> _Step:\n",
                "    def _step(self, m: int) -> _Step:\n        m = max(m - 1, 0)\n",
            ),
        ),
    ),
    Fault(
        "python-unselected-token",
        "python",
        "DiMaS writes the token after the selected one (when it exists)",
        (
            (
                APPLY,
                "                if alpha == 1.0:\n                    out[p] = y  # §6.5: exactly y\n                else:\n                    out[p] = ",
                "                p = min(p + 1, len(out) - 1)\n                if alpha == 1.0:\n                    out[p] = y  # §6.5: exactly y\n                else:\n                    out[p] = ",
            ),
        ),
    ),
    Fault(
        "fitter-transport-direction",
        "fitter",
        "DiMaS fitted in the opposite direction (decrease <-> increase)",
        (
            (
                METHODS,
                '    if cfg.direction == "decrease":\n        plan, src, tgt',
                '    if cfg.direction == "increase":\n        plan, src, tgt',
            ),
        ),
    ),
]


def suite(implementation: str, tree: Path) -> list[list[str]]:
    """The commands that guard one implementation, run inside the worktree."""
    if implementation == "rust":
        return [["cargo", "test", "-p", "steermap", "--quiet"]]
    py = str(PY)
    if implementation == "python":
        return [
            [py, "-m", "steermap_export.reference.conformance", "spec/vectors"],
            [
                py,
                "-m",
                "pytest",
                "-q",
                "-x",
                "-p",
                "no:cacheprovider",
                "python-export/tests/test_reference_apply.py",
                "python-export/tests/test_reference_codec.py",
                "tests/oracle/test_worked_examples.py",
            ],
        ]
    return [[py, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", "python-export/tests/test_fit.py"]]


def run_suite(implementation: str, tree: Path) -> tuple[bool, str]:
    env = dict(os.environ)
    env.pop("CI", None)  # a skipped CLI comparison is fine here: each suite stands on its own
    env["PYTHONPATH"] = str(tree / "python-export")
    env["CARGO_TARGET_DIR"] = str(REPO / "target" / "mutation")
    env["STEERMAP_CLI"] = str(REPO / "target" / "release" / "steermap")
    for cmd in suite(implementation, tree):
        proc = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True)
        if proc.returncode != 0:
            tail = (proc.stdout + proc.stderr).strip().splitlines()[-1:] or [""]
            return False, f"{Path(cmd[0]).name} {' '.join(cmd[1:3])}: exit {proc.returncode} ({tail[0][:90]})"
    return True, "all passed"


def apply_edits(tree: Path, fault: Fault) -> None:
    for rel, old, new in fault.edits:
        path = tree / rel
        text = path.read_text()
        if old not in text:  # every occurrence is mutated: one rule written in several strategies
            raise SystemExit(f"{fault.id}: the text to mutate is not in {rel} (code moved?)")
        path.write_text(text.replace(old, new))


def restore(tree: Path, fault: Fault) -> None:
    subprocess.run(["git", "checkout", "--", *{rel for rel, _, _ in fault.edits}], cwd=tree, check=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", nargs="*", help="fault ids to run (default: all)")
    ap.add_argument("--keep", action="store_true", help="keep the worktree")
    args = ap.parse_args()
    faults = [f for f in FAULTS if not args.only or f.id in args.only]

    tree = Path(tempfile.mkdtemp(prefix="steermap-mutation-")) / "tree"
    subprocess.run(["git", "worktree", "add", "--detach", str(tree), "HEAD"], cwd=REPO, check=True, capture_output=True)
    rows, baseline_ok, all_caught = [], True, True
    try:
        for implementation in sorted({f.implementation for f in faults}):
            t0 = time.time()
            passed, detail = run_suite(implementation, tree)
            rows.append(
                (f"baseline-{implementation}", "no fault", "passes" if passed else "FAILS", detail, time.time() - t0)
            )
            baseline_ok &= passed
        for fault in faults:
            apply_edits(tree, fault)
            t0 = time.time()
            try:
                passed, detail = run_suite(fault.implementation, tree)
            finally:
                restore(tree, fault)
            rows.append((fault.id, fault.description, "MISSED" if passed else "caught", detail, time.time() - t0))
            all_caught &= not passed
    finally:
        if not args.keep:
            subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=REPO, capture_output=True)
            shutil.rmtree(tree.parent, ignore_errors=True)

    print("\n| fault | what | suite | first failure | s |\n|---|---|---|---|---|")
    for fid, what, verdict, detail, secs in rows:
        print(f"| {fid} | {what} | {verdict} | {detail} | {secs:.0f} |")
    caught = sum(r[2] == "caught" for r in rows)
    print(f"\n{caught} of {len(faults)} faults caught; baseline {'passes' if baseline_ok else 'FAILS'}")
    return 0 if baseline_ok and all_caught else 1


if __name__ == "__main__":
    sys.exit(main())
