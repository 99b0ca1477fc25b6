#!/usr/bin/env bash
# The main job on its embedded default: set everything up (scripts/setup.sh), then fit speed
# artifacts (DiMaS + both linear baselines, both directions) on synthetic activations, validate
# and inspect them with the Rust CLI, steer held-out activations with the Rust CLI and the
# Python reference, check that both agree, and write out/demo/summary.md.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/python -m steermap_export.demo --out "${1:-out/demo}"
