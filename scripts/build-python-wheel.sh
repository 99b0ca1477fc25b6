#!/usr/bin/env bash
# Builds the `steermap` Python wheel (bindings/python, PyO3 + maturin; abi3, CPython >= 3.12) and
# installs it, not editable, into a virtual environment (default: the repository's .venv).
#
#   scripts/build-python-wheel.sh [--venv DIR] [--out DIR] [--no-install]
#
# Prints the path of the wheel on the last line. Idempotent: pip reinstalls the freshly built
# wheel (cargo rebuilds only what changed).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=.venv
OUT=target/wheels
INSTALL=1
while [ $# -gt 0 ]; do
  case "$1" in
    --venv) VENV="$2"; shift 2 ;;
    --out) OUT="$2"; shift 2 ;;
    --no-install) INSTALL=0; shift ;;
    *) echo "usage: $0 [--venv DIR] [--out DIR] [--no-install]" >&2; exit 2 ;;
  esac
done
PY="$VENV/bin/python"
[ -x "$PY" ] || { echo "no Python at $PY (run scripts/setup.sh first)" >&2; exit 1; }
if ! "$PY" -m maturin --version >/dev/null 2>&1; then
  "$PY" -m pip install --quiet 'maturin>=1.9,<2'
fi
mkdir -p "$OUT"
version="$(sed -n 's/^version = "\(.*\)"/\1/p' Cargo.toml | head -1)"
rm -f "$OUT"/steermap-"$version"-*.whl
"$PY" -m maturin build --release --quiet -m bindings/python/Cargo.toml --interpreter "$PY" --out "$OUT" >&2
wheel="$(ls -t "$OUT"/steermap-"$version"-*.whl | head -1)"
if [ "$INSTALL" = 1 ]; then
  "$PY" -m pip install --quiet --force-reinstall --no-deps "$wheel"
  "$PY" -c 'import steermap; print("installed steermap", steermap.__version__, "from", steermap.__file__)' >&2
fi
echo "$wheel"
