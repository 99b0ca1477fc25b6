#!/usr/bin/env bash
# The native Python binding per flow-matching step on the paper-sized artifact (n = 3500, d = 720,
# 10 steps), in one run: 1 token; 10 tokens with majority aggregation; a batch of 8 calls --
# Rust `steermap bench`, the binding on numpy, the binding through the LeRobot hook on torch, the
# numpy reference and the paper's torch path; then the hook's overhead on a tiny SmolVLA forward.
# Usage: scripts/bench-python.sh [--quick]    (prints a markdown table; see docs/python-binding.md)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
out=target/bench; mkdir -p "$out"
cargo build --release -p steermap-cli --quiet
"$PY" -c 'import steermap' 2>/dev/null || bash scripts/build-python-wheel.sh >/dev/null
f="$out/paper-structured.steer.safetensors"
[ -f "$f" ] || "$PY" -m steermap_export.reference.bench --write "$f" >/dev/null
"$PY" python-export/benchmarks/native_binding.py --artifact "$f" --json "$out/python-binding.json" "$@"
