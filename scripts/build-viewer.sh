#!/usr/bin/env bash
# Builds the steermap browser viewer into target/viewer/ (or $1): the static page in viewer/
# plus the wasm runtime's `--target web` build (wasm/pkg/web, built by scripts/build-wasm.sh,
# which this script runs when the build is missing). Plain files, no npm toolchain and nothing
# fetched: the result works offline, served by `steermap view` or any static HTTP server.
# Environment: STEERMAP_VIEWER_OUT (default target/viewer).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${1:-${STEERMAP_VIEWER_OUT:-target/viewer}}"
say() { printf '[build-viewer] %s\n' "$*"; }
if [ ! -f wasm/pkg/web/steermap_wasm.js ] || ! grep -q stepTensor wasm/pkg/web/steermap_wasm.js; then
  say "wasm/pkg/web missing or stale: running scripts/build-wasm.sh"
  bash scripts/build-wasm.sh
fi
rm -rf "$OUT"
mkdir -p "$OUT"
cp viewer/index.html viewer/viewer.css viewer/app.mjs viewer/worker.mjs viewer/analysis.mjs "$OUT/"
cp wasm/pkg/web/steermap_wasm.js wasm/pkg/web/steermap_wasm_bg.wasm "$OUT/"
say "done: $OUT ($(du -sh "$OUT" | cut -f1)); serve it with: steermap view FILE..."
