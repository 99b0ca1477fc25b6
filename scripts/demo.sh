#!/usr/bin/env bash
# The paper demo (README "The two commands"): set everything up (scripts/setup.sh), then run
# the DiMaS speed and height protocol with the shipped tiny SmolVLA policies: record rollouts
# in the offline MuJoCo tasks, fit every row (DiMaS with the paper's low-rank solver, DiMaS with
# exact OT, the target-mean control, the shuffled-label and random-direction nulls, FM
# mean-difference and regression) for both features and directions, validate the artifacts
# with the Rust CLI and the wasm build, steer held-out episodes with the native runtime in the
# loop (every call checked against the Python reference), add the prompt baselines, and write
# OUT/report.md, OUT/table.md and OUT/episodes.csv.
#
#   scripts/demo.sh [OUT_DIR]          quick: one policy seed, 3 held-out episodes per task
#                                      (a smoke run of the whole protocol, not evidence)
#   scripts/demo.sh [OUT_DIR] --full   the committed run (examples/paper_demo/results/):
#                                      3 seeds, 50 paired episodes per condition, Settings 2 and 3
# Other flags go to examples/paper_demo/run.py (--help).
set -euo pipefail
cd "$(dirname "$0")/.."
# only what the demo runs: the wheel, the exporter with LeRobot, the CLI and the wasm build (no
# browser, no viewer, not the whole workspace; scripts/test.sh sets up the rest)
STEERMAP_SETUP_FOR="${STEERMAP_SETUP_FOR:-demo}" bash scripts/setup.sh
out="out/paper-demo"
if [ $# -gt 0 ] && [ "${1#--}" = "$1" ]; then out="$1"; shift; fi
mode="--quick"
for a in "$@"; do
  if [ "$a" = "--full" ]; then mode=""; fi
done
args=()
for a in "$@"; do [ "$a" = "--full" ] || args+=("$a"); done
export MUJOCO_GL="${MUJOCO_GL:-egl}"
# ${args[@]+...}: an empty array under `set -u` on older bash
.venv/bin/python examples/paper_demo/run.py --out "$out" $mode ${args[@]+"${args[@]}"}
echo
echo "report: $out/report.md (table: $out/table.md, per-episode data: $out/episodes.csv)"
if [ -n "$mode" ]; then
  echo "this was the quick run (one seed, few episodes); the full run behind the committed results:"
  echo "  scripts/demo.sh $out --full"
fi
