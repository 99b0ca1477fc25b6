#!/usr/bin/env bash
# Runs the cargo-fuzz targets of fuzz/ (docs/fuzzing.md): read_artifact, differential_reader,
# apply_oracle, one after the other, single process each.
#
#   scripts/fuzz.sh [--time SECONDS] [--runs N] [--smoke] [--sanitizer address|none]
#                   [--debug-assertions] [TARGET...]
#
# --time S       stop each target after S seconds (libFuzzer -max_total_time; default 60)
# --runs N       stop each target after N executions (libFuzzer -runs); with --time, the first
#                limit reached stops it
# --smoke        CI mode: 20 s or 20 000 executions per target, whichever comes first
# --sanitizer    cargo-fuzz sanitizer (default address; `none` is about 2x faster)
# --debug-assertions  build with debug assertions and overflow checks (slower)
#
# Installs what it needs on a fresh machine: a nightly toolchain (rustup) and cargo-fuzz (from
# crates.io, `cargo +nightly install cargo-fuzz --locked`, kept in ~/.cargo/bin). Keeps one corpus
# per target in fuzz/corpus/<target>/ (git-ignored); the reader targets' corpora are seeded from
# spec/vectors/cases/*.steer.safetensors. Prints executions, exec/s and final coverage (cov, ft)
# per target; exits non-zero if any target crashed (reproducers in fuzz/artifacts/<target>/).
set -uo pipefail
cd "$(dirname "$0")/.."

TIME=60
RUNS=""
SANITIZER=address
EXTRA_BUILD=()
TARGETS=()
ALL_TARGETS=(read_artifact differential_reader apply_oracle)

usage() { sed -n '2,14p' "$0" | sed 's/^# \{0,1\}//'; }

while [ $# -gt 0 ]; do
  case "$1" in
    --time) TIME="$2"; shift 2 ;;
    --runs) RUNS="$2"; shift 2 ;;
    --smoke) TIME=20; RUNS=20000; shift ;;
    --sanitizer) SANITIZER="$2"; shift 2 ;;
    --debug-assertions) EXTRA_BUILD+=(--debug-assertions); shift ;;
    -h|--help) usage; exit 0 ;;
    -*) echo "fuzz.sh: unknown option $1" >&2; usage >&2; exit 2 ;;
    *) TARGETS+=("$1"); shift ;;
  esac
done
[ ${#TARGETS[@]} -gt 0 ] || TARGETS=("${ALL_TARGETS[@]}")
for t in "${TARGETS[@]}"; do
  case " ${ALL_TARGETS[*]} " in *" $t "*) ;; *) echo "fuzz.sh: unknown target $t" >&2; exit 2 ;; esac
done

# --- toolchain and cargo-fuzz ------------------------------------------------------------------
if ! rustup run nightly rustc --version >/dev/null 2>&1; then
  echo "==> installing the nightly toolchain (rustup)"
  rustup toolchain install nightly --profile minimal || { echo "fuzz.sh: no nightly toolchain" >&2; exit 1; }
fi
if ! cargo +nightly fuzz --version >/dev/null 2>&1; then
  echo "==> installing cargo-fuzz from crates.io"
  cargo +nightly install cargo-fuzz --locked || { echo "fuzz.sh: cargo-fuzz install failed" >&2; exit 1; }
fi
echo "==> $(cargo +nightly fuzz --version), $(rustc +nightly --version)"

# --- build -------------------------------------------------------------------------------------
echo "==> building ${TARGETS[*]} (sanitizer $SANITIZER)"
for t in "${TARGETS[@]}"; do
  (cd fuzz && cargo +nightly fuzz build --sanitizer "$SANITIZER" "${EXTRA_BUILD[@]}" "$t") \
    || { echo "fuzz.sh: build of $t failed" >&2; exit 1; }
done

# --- corpora -----------------------------------------------------------------------------------
# The largest vector is ~20 KiB; reader inputs may grow to twice that.
max_len() {
  case "$1" in
    apply_oracle) echo 4096 ;;
    *) echo 40960 ;;
  esac
}
seed() {
  local dir="fuzz/corpus/$1"
  mkdir -p "$dir"
  case "$1" in
    read_artifact|differential_reader)
      for f in spec/vectors/cases/*.steer.safetensors; do
        [ -e "$dir/$(basename "$f")" ] || cp "$f" "$dir/"
      done ;;
    apply_oracle)
      # Bytes → parameters: any bytes are a valid input; start from a few fixed ones.
      for i in 0 1 2 3 4 5 6 7; do
        [ -e "$dir/seed-$i" ] || head -c 512 /dev/zero | tr '\0' "\\$(printf '%03o' $(( (i * 37 + 1) % 256 )))" >"$dir/seed-$i"
      done ;;
  esac
}

# --- run ---------------------------------------------------------------------------------------
LOGDIR="fuzz/artifacts/logs"  # git-ignored
mkdir -p "$LOGDIR"
status=0
summary=()
for t in "${TARGETS[@]}"; do
  seed "$t"
  log="$LOGDIR/$t.log"
  opts=(-max_total_time="$TIME" -rss_limit_mb=2048 -max_len="$(max_len "$t")" -print_final_stats=1
        -timeout=30)
  [ -n "$RUNS" ] && opts+=(-runs="$RUNS")
  echo "==> $t: ${opts[*]}"
  start=$(date +%s)
  (cd fuzz && cargo +nightly fuzz run --sanitizer "$SANITIZER" "${EXTRA_BUILD[@]}" "$t" "corpus/$t" -- "${opts[@]}") >"$log" 2>&1
  rc=$?
  secs=$(( $(date +%s) - start ))
  execs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$log" | grep -o '[0-9]*$' | tail -1)
  rate=$(grep -o 'stat::average_exec_per_sec: *[0-9]*' "$log" | grep -o '[0-9]*$' | tail -1)
  last=$(grep -E '^#[0-9]+' "$log" | grep -o 'cov: [0-9]* ft: [0-9]*' | tail -1)
  # libFuzzer's corpus size (units kept after reduction); the directory also keeps older files.
  corp=$(grep -E '^#[0-9]+' "$log" | grep -o 'corp: [0-9]*' | tail -1 | grep -o '[0-9]*$')
  if [ $rc -ne 0 ]; then
    status=1
    echo "!! $t failed (exit $rc); log $log; reproducers in fuzz/artifacts/$t/"
    grep -E 'panicked|ERROR: libFuzzer|SUMMARY|Test unit written' "$log" | head -10
  fi
  line="$t: rc=$rc execs=${execs:-?} time=${secs}s exec/s=${rate:-?} ${last:-cov: ? ft: ?} corpus=$corp"
  echo "$line"
  summary+=("$line")
done

echo
echo "==> summary"
printf '%s\n' "${summary[@]}"
exit $status
