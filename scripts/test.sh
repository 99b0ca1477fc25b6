#!/usr/bin/env bash
# Runs every steermap test: style (cargo fmt, clippy -D warnings, ruff), Rust unit/integration/
# property tests (incl. the C and C++ examples of the C ABI over every vector), native
# conformance, vector determinism (regenerate and diff), the Python reference and the Python
# binding on the same vectors, the binding's tests, the Python test suite (exporter, LeRobot
# integration, cross-implementation checks, closed-form oracle, packaging; with CI=true an
# undeclared skip fails), the WebAssembly runs in Node and headless Chromium (and the npm
# package), a crates.io dry run of the core and the CLI, and a short run of every fuzz target.
# Sets up first (scripts/setup.sh, idempotent). Exit status is non-zero if any stage failed.
set -uo pipefail
cd "$(dirname "$0")/.."
export STEERMAP_CACHE="${STEERMAP_CACHE:-$HOME/.cache/steermap}"
bash scripts/setup.sh || { echo "setup failed" >&2; exit 1; }

PY=.venv/bin/python
STEERMAP=target/release/steermap
passed=0; failed=0; failed_names=()
stage() {
  local name="$1"; shift
  printf '\n==> %s\n' "$name"
  if "$@"; then passed=$((passed + 1)); else failed=$((failed + 1)); failed_names+=("$name"); fi
}

regen_vectors_and_diff() {
  local tmp; tmp="$(mktemp -d)"
  "$PY" -m steermap_export.reference.vectors "$tmp/vectors" >/dev/null || return 1
  if ! diff -r "$tmp/vectors" spec/vectors >/dev/null; then
    echo "spec/vectors differs from a fresh regeneration:"; diff -rq "$tmp/vectors" spec/vectors | head -20
    rm -rf "$tmp"; return 1
  fi
  rm -rf "$tmp"; echo "vectors regenerate byte-identically"
}

# Packages the core and the CLI together and builds the CLI against the packaged core. cargo
# treats that packaged core as a registry crate and reuses any earlier build (and unpacked copy)
# of steermap 0.1.0, so an old core would be compiled instead of today's: verify in a fresh target
# directory (about a minute) after removing our crates' unpacked copies.
publish_dry_run() {
  local home="${CARGO_HOME:-$HOME/.cargo}" tmp rc
  rm -rf "$home"/registry/src/*/steermap-[0-9]* "$home"/registry/src/*/steermap-cli-[0-9]*
  tmp="$(mktemp -d)"
  CARGO_TARGET_DIR="$tmp" cargo publish --dry-run -p steermap -p steermap-cli --allow-dirty --quiet
  rc=$?
  rm -rf "$tmp"
  return $rc
}

ruff_checks() {
  .venv/bin/ruff check python-export examples tests scripts bindings && .venv/bin/ruff format --check python-export examples tests scripts bindings
}

stage "cargo fmt --check" cargo fmt --all --check
stage "cargo clippy (-D warnings)" cargo clippy --workspace --all-targets --quiet -- -D warnings
stage "ruff check + ruff format --check" ruff_checks
stage "cargo test (workspace)" cargo test --workspace --release --quiet
stage "native conformance (steermap conformance spec/vectors)" "$STEERMAP" conformance spec/vectors
stage "vectors are reproducible" regen_vectors_and_diff
stage "reference conformance (Python)" "$PY" -m steermap_export.reference.conformance spec/vectors
stage "python binding conformance (python -m steermap.conformance)" "$PY" -m steermap.conformance spec/vectors
stage "pytest (bindings/python)" "$PY" -m pytest -q -rs -p no:cacheprovider bindings/python/tests
stage "pytest (python-export, tests/)" "$PY" -m pytest -q -rs -p no:cacheprovider python-export/tests tests
stage "wasm conformance (Node + Chromium) and npm package" node --test tests/wasm/
stage "cargo publish --dry-run (core + CLI)" publish_dry_run
stage "fuzz smoke (scripts/fuzz.sh --smoke: every target, 20 s or 20 000 runs)" bash scripts/fuzz.sh --smoke

printf '\n'
for n in "${failed_names[@]}"; do echo "FAILED stage: $n"; done
echo "stages: $passed passed, $failed failed"
[ "$failed" -eq 0 ]
