#!/usr/bin/env bash
# Apply benchmark matrix (issue 12), one command, one run, the load average printed per section:
#   1. the machine's limits: read bandwidth (faer GEMV over the 10 MB source set, L3-resident on
#      a 32 MB L3, and over 256 MB, beyond the caches; the old summing loop beside it) and copy
#      bandwidth (core/examples/membw.rs);
#   2. the native matrix: distribution {near, structured, isotropic, real (activations of
#      the shipped demo policy, core/benches/fixtures/demo-activations.safetensors, when the
#      matrix reads it: the `real` rows)} × shape {1 token, 10 tokens majority, batch 8 × 10} × storage
#      {F32, F16, BF16} (cargo bench -p steermap --bench matrix; it prints its own SGEMM peak);
#   3. the criterion apply bench (not with --quick);
#   4. `steermap bench` on near-source blocks: 1 token, and 10 tokens with --calls 8 (the batch
#      path, Prepared::apply_batch), on the matrix's n = 3500, d = 720 artifacts and on the
#      paper artifacts in target/bench (if present);
#   5. the wasm rows (node tests/wasm/bench-matrix.mjs): every case of the matrix through the
#      wasm package (simd128), each beside the native time of the same artifact and queries.
#      The wasm package is rebuilt first (scripts/build-wasm.sh) so that wasm and native run
#      the same core; --no-wasm-build uses the existing wasm/pkg (or $STEERMAP_WASM_PKG).
# Usage: scripts/bench-matrix.sh [--quick] [--no-wasm-build]
#   --quick: F32 only, shorter timings, no criterion.
# Honours CARGO_TARGET_DIR and STEERMAP_MATRIX_STAT=min (minima instead of medians, in the native
# matrix and the wasm rows; on a loaded machine long calls are preempted more often). The machine
# is shared: compare within a row, not across runs.
set -euo pipefail
cd "$(dirname "$0")/.."
quick=0
wasm_build=1
for a in "$@"; do
  case "$a" in
    --quick) quick=1 ;;
    --no-wasm-build) wasm_build=0 ;;
    *) echo "usage: scripts/bench-matrix.sh [--quick] [--no-wasm-build]" >&2; exit 2 ;;
  esac
done
section() { echo; echo "==> $1   [load average: $(cut -d' ' -f1-3 /proc/loadavg)]"; }
quiet() { grep -v -E '^\s*(Compiling|Finished|Running|Blocking|Downloaded|Updating)' || true; }
TARGET_DIR="$(cargo metadata --format-version 1 --no-deps | sed -n 's/.*"target_directory":"\([^"]*\)".*/\1/p')"
budget=1
[ "$quick" = 1 ] && budget=0.5

echo "bench-matrix: $(date -u +%FT%TZ), commit $(git rev-parse --short HEAD)$(git diff --quiet HEAD -- core cli wasm || echo ' (+ uncommitted changes in core/cli/wasm)'), $(nproc) cores"
echo "   CPU: $(sed -n 's/^model name\s*: //p' /proc/cpuinfo | head -1); L3: $(lscpu 2>/dev/null | sed -n 's/^L3 cache:\s*//p')"

# Everything native is built before any timing, so no section times against a compile.
cargo build --release -p steermap --examples --quiet
cargo build --release -p steermap-cli --quiet
cargo bench -p steermap --bench matrix --no-run --quiet 2>&1 | quiet
data="$TARGET_DIR/bench-matrix"
rm -rf "$data"
"$TARGET_DIR/release/examples/matrix_data" write "$data" --quick 2>&1

section "1. limits (core/examples/membw.rs, one thread)"
"$TARGET_DIR/release/examples/membw" --budget "$budget"

section "2. native matrix (cargo bench -p steermap --bench matrix)"
if [ "$quick" = 1 ]; then
  STEERMAP_MATRIX_QUICK=1 cargo bench -p steermap --bench matrix 2>&1 | quiet
else
  cargo bench -p steermap --bench matrix 2>&1 | quiet
  section "3. criterion (cargo bench -p steermap --bench apply)"
  cargo bench -p steermap --bench apply -- --noplot 2>&1 | grep -E '^apply/|time:' || true
fi

section "4. steermap bench (near-source blocks; --calls 8: Prepared::apply_batch)"
cli="$TARGET_DIR/release/steermap"
iters=500
[ "$quick" = 1 ] && iters=200
"$cli" bench "$data/near-F32-t1.steer.safetensors" --iters "$iters" | grep -E '^apply' | sed 's|^|n=3500 d=720 T=[0]: |'
"$cli" bench "$data/near-F32-t10.steer.safetensors" --tokens 10 --iters "$iters" --calls 8 | grep -E '^apply' | sed 's|^|n=3500 d=720 T=0..9: |'
for f in target/bench/paper-*.steer.safetensors; do
  [ -f "$f" ] || continue
  "$cli" bench "$f" --iters "$iters" --calls 8 | grep -E '^apply' | sed "s|^|$(basename "$f"): |"
done

section "5. wasm rows (node tests/wasm/bench-matrix.mjs)"
if ! command -v node >/dev/null; then
  echo "(node not installed: no wasm rows)"
else
  if [ "$wasm_build" = 1 ]; then
    bash scripts/build-wasm.sh 2>&1 | grep -E 'error|warning|SIMD \(v128\) instructions in the module' || true
  fi
  wasm_args=(--budget "$budget")
  [ "$quick" = 1 ] && wasm_args+=(--quick)
  CARGO_TARGET_DIR="$TARGET_DIR" node tests/wasm/bench-matrix.mjs "${wasm_args[@]}" ||
    echo "(wasm rows unavailable: build the wasm package with scripts/build-wasm.sh)"
fi
echo; echo "load average at end: $(cut -d' ' -f1-3 /proc/loadavg)"
