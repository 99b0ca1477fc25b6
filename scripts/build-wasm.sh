#!/usr/bin/env bash
# Builds the steermap WebAssembly module (crate steermap-wasm), idempotently:
#   1. ensures the wasm32-unknown-unknown target and the pinned wasm-bindgen-cli (same version as
#      the wasm-bindgen crate pin in Cargo.toml; installed under $STEERMAP_CACHE only if missing
#      or of another version),
#   2. cargo build --release --target wasm32-unknown-unknown with SIMD (simd128) enabled,
#   3. wasm-bindgen → wasm/pkg/node (--target nodejs) and wasm/pkg/web (--target web), with
#      TypeScript declarations and a package.json each marking its module system (the npm package
#      wasm/package.json ships both; `npm pack wasm` makes the tarball),
#   3b. the same crate again with simd128 + relaxed-simd (own target dir <target>/wasm-relaxed,
#      so neither build invalidates the other) → wasm/pkg/node-relaxed (glue + module) and
#      wasm/pkg/web-relaxed (module only: its JS glue must equal pkg/web's, checked), and the
#      entry points wasm/pkg/{node,web}/index.js (+ .d.ts) from wasm/loader/, which load the
#      relaxed module where WebAssembly.validate accepts a relaxed-SIMD probe, else the simd128
#      one (STEERMAP_WASM_MODULE=simd128|relaxed forces one; see wasm/README.md),
#   4. builds the native examples used by the tests and the benchmark (gen_artifact,
#      native_apply) and the npm test dependencies of tests/wasm (npm ci, when missing),
#   5. prints the module size (raw / gzip -9) and the number of SIMD (v128) instructions.
# Environment:
#   STEERMAP_CACHE   tool cache (default ~/.cache/steermap)
#   WASM_BINDGEN     use this wasm-bindgen binary instead (must report the pinned version)
#   STEERMAP_WASM_NO_SIMD=1  build without simd128 and without the relaxed module (for
#                            comparison only; the entry points then always load pkg/{node,web})
set -euo pipefail
cd "$(dirname "$0")/.."
STEERMAP_CACHE="${STEERMAP_CACHE:-$HOME/.cache/steermap}"
TARGET=wasm32-unknown-unknown
OUT=wasm/pkg

say() { printf '[build-wasm] %s\n' "$*"; }
die() { printf '[build-wasm] error: %s\n' "$*" >&2; exit 1; }

# The CLI must match the wasm-bindgen crate exactly (the schema version is checked).
WB_VERSION="$(sed -n 's/^wasm-bindgen *= *"=\([0-9.]*\)".*/\1/p' Cargo.toml | head -1)"
[ -n "$WB_VERSION" ] || die "no exact wasm-bindgen pin (wasm-bindgen = \"=X.Y.Z\") in Cargo.toml"

if ! rustup target list --installed 2>/dev/null | grep -qx "$TARGET"; then
  say "installing Rust target $TARGET"
  rustup target add "$TARGET"
fi

WB="${WASM_BINDGEN:-$STEERMAP_CACHE/wasm-bindgen-$WB_VERSION/bin/wasm-bindgen}"
if [ "$("$WB" --version 2>/dev/null || true)" != "wasm-bindgen $WB_VERSION" ]; then
  [ -z "${WASM_BINDGEN:-}" ] || die "$WASM_BINDGEN is not wasm-bindgen $WB_VERSION"
  say "installing wasm-bindgen-cli $WB_VERSION into $STEERMAP_CACHE/wasm-bindgen-$WB_VERSION (takes minutes)"
  cargo install wasm-bindgen-cli --version "$WB_VERSION" --root "$STEERMAP_CACHE/wasm-bindgen-$WB_VERSION"
  [ "$("$WB" --version)" = "wasm-bindgen $WB_VERSION" ] || die "wasm-bindgen-cli install failed"
fi

# simd128 only for the wasm target (the variable does not touch native builds or build
# scripts), so the release build of the rest of the workspace is not invalidated.
if [ "${STEERMAP_WASM_NO_SIMD:-0}" = 1 ]; then
  export CARGO_TARGET_WASM32_UNKNOWN_UNKNOWN_RUSTFLAGS="${CARGO_TARGET_WASM32_UNKNOWN_UNKNOWN_RUSTFLAGS:-}"
else
  export CARGO_TARGET_WASM32_UNKNOWN_UNKNOWN_RUSTFLAGS="${CARGO_TARGET_WASM32_UNKNOWN_UNKNOWN_RUSTFLAGS:-} -C target-feature=+simd128"
fi
say "cargo build -p steermap-wasm --release --target $TARGET (RUSTFLAGS:${CARGO_TARGET_WASM32_UNKNOWN_UNKNOWN_RUSTFLAGS})"
cargo build -p steermap-wasm --release --target "$TARGET" --quiet
TARGET_DIR="$(cargo metadata --format-version 1 --no-deps | sed -n 's/.*"target_directory":"\([^"]*\)".*/\1/p')"
RAW="$TARGET_DIR/$TARGET/release/steermap_wasm.wasm"
[ -f "$RAW" ] || die "$RAW not built"

# bindgen RAW SUFFIX: wasm-bindgen → $OUT/node$SUFFIX and $OUT/web$SUFFIX.
bindgen() {
  local raw="$1" suffix="$2" t dir
  for t in nodejs web; do
    dir="$OUT/$([ "$t" = nodejs ] && echo node || echo web)$suffix"
    rm -rf "$dir"
    "$WB" --target "$t" --typescript --remove-name-section --remove-producers-section --out-dir "$dir" "$raw"
    [ -f "$dir/steermap_wasm.d.ts" ] || die "no TypeScript declarations in $dir"
    # The npm package (wasm/package.json) ships both builds: mark each one's module system.
    printf '{ "type": "%s" }\n' "$([ "$t" = nodejs ] && echo commonjs || echo module)" > "$dir/package.json"
  done
}
bindgen "$RAW" ""

# The relaxed-SIMD module (step 3b).
rm -rf "$OUT/node-relaxed" "$OUT/web-relaxed"
RELAXED_BUILT=false
if [ "${STEERMAP_WASM_NO_SIMD:-0}" != 1 ]; then
  RELAXED_TARGET_DIR="$TARGET_DIR/wasm-relaxed"
  say "cargo build -p steermap-wasm --release --target $TARGET (RUSTFLAGS:${CARGO_TARGET_WASM32_UNKNOWN_UNKNOWN_RUSTFLAGS},+relaxed-simd; target dir $RELAXED_TARGET_DIR)"
  CARGO_TARGET_WASM32_UNKNOWN_UNKNOWN_RUSTFLAGS="${CARGO_TARGET_WASM32_UNKNOWN_UNKNOWN_RUSTFLAGS},+relaxed-simd" \
    CARGO_TARGET_DIR="$RELAXED_TARGET_DIR" cargo build -p steermap-wasm --release --target "$TARGET" --quiet
  RAW_RELAXED="$RELAXED_TARGET_DIR/$TARGET/release/steermap_wasm.wasm"
  [ -f "$RAW_RELAXED" ] || die "$RAW_RELAXED not built"
  bindgen "$RAW_RELAXED" "-relaxed"
  # pkg/web/index.js instantiates either module with pkg/web's glue: it must be the same code.
  for t in node web; do
    cmp -s "$OUT/$t/steermap_wasm.js" "$OUT/$t-relaxed/steermap_wasm.js" \
      || die "the relaxed and simd128 builds have different $t glue (wasm/loader assumes one glue)"
  done
  ( cd "$OUT/web-relaxed" && rm -f steermap_wasm.js steermap_wasm.d.ts steermap_wasm_bg.wasm.d.ts package.json )
  RELAXED_BUILT=true
fi
for t in node web; do
  sed "s/__RELAXED_BUILT__/$RELAXED_BUILT/" "wasm/loader/$t.js" > "$OUT/$t/index.js"
  cp "wasm/loader/$t.d.ts" "$OUT/$t/index.d.ts"
done

say "native examples (gen_artifact, native_apply) for tests and benchmark"
cargo build -p steermap-wasm --release --examples --quiet

if [ ! -f tests/wasm/node_modules/@msgpack/msgpack/package.json ]; then
  say "npm ci (tests/wasm)"
  npm ci --prefix tests/wasm --no-audit --no-fund --loglevel=error
fi

MOD="$OUT/web/steermap_wasm_bg.wasm"
raw=$(wc -c < "$MOD")
gz=$(gzip -9 -c "$MOD" | wc -c)
say "module $MOD: $raw bytes raw, $gz bytes gzip -9"
if command -v wasm-objdump >/dev/null 2>&1; then
  simd=$(wasm-objdump -d "$MOD" | grep -cE ' (v128|i8x16|i16x8|i32x4|i64x2|f32x4|f64x2)\.' || true)
  say "SIMD (v128) instructions in the module: $simd (wasm-objdump -d)"
  # Per crate, from the cargo output (which still has its name section): where the SIMD code is.
  wasm-objdump -d "$RAW" | awk '
    function crate(n,  m, len) { if (n !~ /^_ZN[0-9]+/) return "(other)"; m = substr(n, 4); len = m + 0;
                                 return substr(m, length(len "") + 1, len) }
    / func\[[0-9]+\] </ { name = $0; sub(/^[^<]*</, "", name); sub(/>:$/, "", name); cr = crate(name) }
    / (v128|i8x16|i16x8|i32x4|i64x2|f32x4|f64x2)\./ { c[cr]++; if (!(name in seen)) { seen[name] = 1; f[cr]++ } }
    END { for (k in c) printf "  %6d v128 instructions in %4d functions of %s\n", c[k], f[k], k }' | sort -rn | head -12
  if [ "${STEERMAP_WASM_NO_SIMD:-0}" != 1 ] && [ "$simd" -eq 0 ]; then
    say "warning: no SIMD instructions although simd128 is enabled"
  fi
else
  say "wasm-objdump (Debian package wabt) not found: SIMD instruction count not checked"
fi
if [ "$RELAXED_BUILT" = true ]; then
  MODR="$OUT/web-relaxed/steermap_wasm_bg.wasm"
  say "relaxed module $MODR: $(wc -c < "$MODR") bytes raw, $(gzip -9 -c "$MODR" | wc -c) bytes gzip -9"
  if command -v wasm-objdump >/dev/null 2>&1; then
    say "relaxed-SIMD instructions in it: $(wasm-objdump -d "$MODR" | grep -c 'relaxed' || true) (wasm-objdump -d)"
  fi
fi
say "done: $OUT/node (CommonJS, Node) and $OUT/web (ES module, browsers), entries index.js; relaxed module: $RELAXED_BUILT"
