#!/usr/bin/env bash
# Times apply per flow-matching step for the paper-sized artifact (n = 3500, d = 720, 1 token,
# 10 steps, gate firing) natively (Rust: criterion bench + `steermap bench`) and in the Python
# reference implementation, in one run on the same artifacts, and prints the ratio.
# Usage: scripts/bench-apply.sh [--quick]   (--quick: skip criterion, CLI timings only)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
out=target/bench; mkdir -p "$out"
cargo build --release -p steermap-cli --quiet
for kind in structured isotropic; do
  f="$out/paper-$kind.steer.safetensors"
  if [ ! -f "$f" ]; then
    flag=""; [ "$kind" = isotropic ] && flag="--isotropic"
    "$PY" -m steermap_export.reference.bench --write "$f" $flag >/dev/null
  fi
done

if [ "${1:-}" != --quick ]; then
  echo "==> criterion (cargo bench -p steermap --bench apply): synthetic structured/isotropic sets"
  cargo bench -p steermap --bench apply -- --noplot 2>&1 | grep -E '^apply/|time:' || true
fi

printf '\n%-12s %14s %14s %10s\n' data "native us/step" "reference us/step" ratio
for kind in structured isotropic; do
  f="$out/paper-$kind.steer.safetensors"
  native=$(target/release/steermap bench "$f" --iters 2000 | sed -n 's/.*mean \([0-9.]*\) us.*/\1/p')
  ref=$("$PY" -m steermap_export.reference.bench --time "$f" --iters 20 | sed -n 's/reference_apply_us_per_step=//p')
  ratio=$("$PY" -c "print(f'{$ref / $native:.0f}x')")
  printf '%-12s %14s %14s %10s\n' "$kind" "$native" "$ref" "$ratio"
done
