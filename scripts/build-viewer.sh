#!/usr/bin/env bash
# Builds the steermap browser viewer into target/viewer/ (or $1) from the static page in viewer/
# and the wasm runtime's `--target web` build (wasm/pkg/web, built by scripts/build-wasm.sh,
# which this script runs when the build is missing):
#   index.html  one self-contained file (viewer/bundle.mjs inlines CSS, scripts, the worker and
#               the wasm module): works offline, from file:// and served by `steermap view`;
#   dev/        the same page as separate ES modules (needs HTTP; for reading and debugging).
# Only node (no npm packages) and cp; nothing is fetched.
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
mkdir -p "$OUT/dev"
# dev/: the page as separate ES modules (needs an HTTP origin; easiest to read and debug).
cp viewer/index.html viewer/viewer.css viewer/app.mjs viewer/worker.mjs viewer/analysis.mjs "$OUT/dev/"
cp wasm/pkg/web/steermap_wasm.js wasm/pkg/web/steermap_wasm_bg.wasm "$OUT/dev/"
# index.html: one self-contained file (CSS, scripts, worker and wasm inlined): offline, HTTP, file://.
node viewer/bundle.mjs viewer wasm/pkg/web "$OUT/index.html"
say "done: $OUT ($(du -sh "$OUT" | cut -f1)); serve it with: steermap view FILE..."
