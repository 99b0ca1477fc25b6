#!/usr/bin/env bash
# Builds the steermap browser viewer into target/viewer/ (or $1) from the static page in viewer/
# and the wasm runtime's `--target web` build (wasm/pkg/web, built by scripts/build-wasm.sh,
# which this script runs when the build is missing):
#   dev/        the page as separate ES modules next to the wasm glue and module (needs HTTP;
#               for reading and debugging);
#   index.html  one self-contained file (viewer/bundle.mjs, esbuild: CSS, scripts, the worker and
#               the wasm module inlined): works offline, from file:// and served by `steermap view`.
# Toolchain: esbuild at the exact version of viewer/package.json + package-lock.json, installed
# into viewer/node_modules by `npm ci` when missing or not the locked version (--prefer-offline:
# from npm's cache once it has been installed once, so rebuilds need no network).
# Environment: STEERMAP_VIEWER_OUT (default target/viewer).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT="${1:-${STEERMAP_VIEWER_OUT:-target/viewer}}"
say() { printf '[build-viewer] %s\n' "$*"; }
die() { printf '[build-viewer] error: %s\n' "$*" >&2; exit 1; }
command -v node >/dev/null 2>&1 || die "node not found (Node >= 18 builds the viewer)"
if [ ! -f wasm/pkg/web/steermap_wasm.js ] || ! grep -q stepTensor wasm/pkg/web/steermap_wasm.js; then
  say "wasm/pkg/web missing or stale: running scripts/build-wasm.sh"
  bash scripts/build-wasm.sh
fi
# The locked esbuild (an exact version; the lock pins its platform binary's integrity too).
locked_ok() {
  node -e '
    const fs = require("fs");
    const want = JSON.parse(fs.readFileSync("viewer/package-lock.json", "utf8")).packages["node_modules/esbuild"].version;
    let have = null;
    try { have = JSON.parse(fs.readFileSync("viewer/node_modules/esbuild/package.json", "utf8")).version; } catch {}
    process.exit(have === want ? 0 : 1);' 2>/dev/null
}
if ! locked_ok; then
  command -v npm >/dev/null 2>&1 || die "npm not found (it installs the pinned esbuild from viewer/package-lock.json)"
  say "npm ci (viewer: esbuild from package-lock.json)"
  npm ci --prefix viewer --prefer-offline --no-audit --no-fund --loglevel=error
  locked_ok || die "viewer/node_modules/esbuild is not the version in viewer/package-lock.json after npm ci"
fi
rm -rf "$OUT"
mkdir -p "$OUT/dev"
# dev/: the page as separate ES modules (needs an HTTP origin; easiest to read and debug). It is
# also what the bundler reads: the sources next to the wasm glue they import.
cp viewer/index.html viewer/viewer.css viewer/*.mjs "$OUT/dev/"
rm "$OUT/dev/bundle.mjs"
cp wasm/pkg/web/steermap_wasm.js wasm/pkg/web/steermap_wasm_bg.wasm "$OUT/dev/"
# index.html: one self-contained file (CSS, scripts, worker and wasm inlined): offline, HTTP, file://.
node viewer/bundle.mjs "$OUT/dev" "$OUT/index.html"
say "done: $OUT ($(du -sh "$OUT" | cut -f1)); serve it with: steermap view FILE..."
