#!/usr/bin/env bash
# Sets up everything steermap needs on a fresh machine, idempotently:
#   - Rust release build of the workspace (core, CLI, wasm crate),
#   - the wasm32 target, the pinned wasm-bindgen-cli (cached under $STEERMAP_CACHE) and the wasm build,
#   - a project-local Python 3.12 virtual environment (.venv) with the `steermap` wheel (the Rust
#     core's Python binding, built with maturin), steermap-export, its test deps
#     (incl. wasmtime) and, unless STEERMAP_NO_LEROBOT=1, LeRobot + MuJoCo,
#   - Debian's chromium for the browser conformance run.
# Environment knobs:
#   STEERMAP_CACHE        where tools are cached (default: ~/.cache/steermap)
#   STEERMAP_PYTHON       the Python >= 3.12 to create .venv with (default: found on PATH or via pyenv)
#   STEERMAP_NO_LEROBOT=1 skip the (large, ~5.6 GB) LeRobot/torch/MuJoCo install
#   STEERMAP_SKIP_BROWSER=1 skip installing chromium
#   STEERMAP_SETUP_FOR=demo only what scripts/demo.sh runs: the CLI instead of the whole Rust
#                         workspace, no viewer, no browser (scripts/test.sh sets up everything)
set -euo pipefail
cd "$(dirname "$0")/.."
export STEERMAP_CACHE="${STEERMAP_CACHE:-$HOME/.cache/steermap}"
mkdir -p "$STEERMAP_CACHE"

step() { printf '\n==> %s\n' "$*"; }

step "Python virtual environment (.venv, Python >= 3.12)"
# Python >= 3.12 (LeRobot >= 0.5 needs it): $STEERMAP_PYTHON, then python3.12/3.13 on PATH, then
# any 3.12+ that pyenv knows (its shims print "command not found" for versions not selected, so
# every probe is silent).
py_ok() { "$1" -c 'import sys; sys.exit(sys.version_info < (3, 12))' >/dev/null 2>&1; }
find_python() {
  local cand v
  for cand in "${STEERMAP_PYTHON:-}" python3.12 python3.13 python3; do
    [ -n "$cand" ] && py_ok "$cand" && { command -v "$cand"; return; }
  done
  if command -v pyenv >/dev/null 2>&1; then
    for v in $(pyenv versions --bare 2>/dev/null | grep -E '^3\.(1[2-9])(\.|$)' | sort -V); do
      cand="$(pyenv root)/versions/$v/bin/python3"
      py_ok "$cand" && { echo "$cand"; return; }
    done
  fi
  return 1
}
if [ ! -x .venv/bin/python ]; then
  PY="$(find_python)" || { echo "error: Python >= 3.12 not found (LeRobot >= 0.5 needs it); set STEERMAP_PYTHON" >&2; exit 1; }
  echo "using $PY"
  "$PY" -m venv .venv
  .venv/bin/python -m pip install -q --upgrade pip
fi
extras="test"
if [ "${STEERMAP_NO_LEROBOT:-0}" != 1 ]; then extras="test,lerobot"; fi
step "steermap Python wheel (bindings/python: PyO3 + maturin, abi3; the exporter depends on it)"
bash scripts/build-python-wheel.sh >/dev/null
# pip is quick when everything is already satisfied; the pip cache makes a fresh install fast.
.venv/bin/python -m pip install -q -e "python-export[$extras]"

for_demo=0
if [ "${STEERMAP_SETUP_FOR:-all}" = demo ]; then for_demo=1; fi
if [ "$for_demo" = 1 ]; then
  step "Rust CLI (release; the demo validates every artifact with it)"
  cargo build --release -p steermap-cli --quiet
else
  step "Rust workspace (release)"
  cargo build --release --workspace --quiet
fi

step "WebAssembly build"
bash scripts/build-wasm.sh

if [ "$for_demo" = 0 ]; then
  step "Viewer (target/viewer/index.html, one self-contained file on the wasm build)"
  bash scripts/build-viewer.sh
fi

if ! command -v cc >/dev/null 2>&1 || ! command -v c++ >/dev/null 2>&1; then
  step "C and C++ compilers (Debian build-essential) for the C ABI tests"
  if [ "$(id -u)" = 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq build-essential >/dev/null
  else
    echo "warning: cc/c++ missing and not root; install Debian's build-essential package" >&2
  fi
fi

if [ "$for_demo" = 0 ] && [ "${STEERMAP_SKIP_BROWSER:-0}" != 1 ] && ! command -v chromium >/dev/null 2>&1; then
  step "Chromium (Debian package) for the browser conformance run"
  if [ "$(id -u)" = 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
  else
    echo "warning: chromium missing and not root; install Debian's chromium package or set STEERMAP_SKIP_BROWSER=1" >&2
  fi
fi
echo "setup done"
