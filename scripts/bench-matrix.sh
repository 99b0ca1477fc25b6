#!/usr/bin/env bash
# Apply benchmark matrix (issue 12), one run: query distribution {near a source row, fresh
# structured, fresh isotropic} × shape {1 token, 10 tokens majority, batch 8 × 10} × storage
# {F32, F16, BF16}, native, with the machine's measured read/copy bandwidth and faer SGEMM rate;
# then the criterion apply bench, `steermap bench` on the paper artifacts and (if node is
# installed) the wasm benchmark. The machine is shared: the load average is printed per row.
# Usage: scripts/bench-matrix.sh [--quick]   (--quick: F32 only, no criterion, no wasm)
set -euo pipefail
cd "$(dirname "$0")/.."
quick=${1:-}
echo "==> matrix (cargo bench -p steermap --bench matrix)"
if [ "$quick" = --quick ]; then
  STEERMAP_MATRIX_QUICK=1 cargo bench -p steermap --bench matrix 2>&1 | grep -v -E '^\s*(Compiling|Finished|Running|Blocking)'
else
  cargo bench -p steermap --bench matrix 2>&1 | grep -v -E '^\s*(Compiling|Finished|Running|Blocking)'
  echo; echo "==> criterion (cargo bench -p steermap --bench apply)"
  cargo bench -p steermap --bench apply -- --noplot 2>&1 | grep -E '^apply/|time:' || true
fi
cargo build --release -p steermap-cli --quiet
echo; echo "==> steermap bench (paper artifacts in target/bench, if present)"
for f in target/bench/paper-*.steer.safetensors; do
  [ -f "$f" ] || continue
  target/release/steermap bench "$f" --iters 500 | grep -E 'apply per step' | sed "s|^|$(basename "$f"): |"
done
if [ "$quick" != --quick ] && command -v node >/dev/null && [ -f tests/wasm/bench.mjs ]; then
  echo; echo "==> wasm (node tests/wasm/bench.mjs, 1 token)"
  node tests/wasm/bench.mjs --iters 200 || echo "(wasm benchmark unavailable: build the wasm package first)"
fi
