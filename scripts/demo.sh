#!/usr/bin/env bash
# The main job on its embedded default (README "The two commands"): set everything up
# (scripts/setup.sh), then run the paper demo with the shipped tiny SmolVLA: record baseline
# rollouts in the offline MuJoCo task, fit speed and z-displacement artifacts in both directions
# (DiMaS + both linear baselines), validate them with the Rust CLI and the wasm build, run
# steered rollouts at alpha 0.5 and an alpha sweep, check native == reference on every steered
# call, and write out/paper-demo/report.md with PNG plots (~9 minutes after setup).
#   scripts/demo.sh [OUT_DIR] [--quick]
# The synthetic-data example (seconds, no LeRobot): .venv/bin/python examples/synthetic/run.py
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
out="out/paper-demo"
if [ $# -gt 0 ] && [ "${1#--}" = "$1" ]; then out="$1"; shift; fi
exec .venv/bin/python examples/paper_demo/run.py --out "$out" "$@"
