#!/usr/bin/env bash
# Bounded fuzz run over the greedygp_rt loaders: the predictor's, the online model's and
# the shared model's (+ prediction, and online updates, of files that load).
#   csrc/fuzz/run_fuzz.sh [SECONDS] [SEED]     (default 300 s, seed 1)
# With clang: libFuzzer (coverage-guided). Without it: the standalone seeded mutation
# loop of fuzz_main.c, built with the default compiler under ASan + UBSan when available.
# Exit status 0: no crash, sanitizer report or harness failure in that time.
set -euo pipefail
seconds="${1:-300}"
seed="${2:-1}"
here="$(cd "$(dirname "$0")/.." && pwd)"
build="$here/build-fuzz"
if command -v clang >/dev/null 2>&1; then
  cmake -S "$here" -B "$build" -DCMAKE_C_COMPILER=clang -DGGRT_FUZZ=ON \
    -DGGRT_BUILD_TESTS=OFF -DGGRT_BUILD_BENCH=OFF >/dev/null
  cmake --build "$build" >/dev/null
  mkdir -p "$build/seeds" "$build/corpus"
  "$build/make_seeds" "$build/seeds"
  cd "$build"
  exec ./fuzz_load -seed="$seed" -max_total_time="$seconds" -max_len=16384 \
    -rss_limit_mb=2048 -print_final_stats=1 corpus seeds
fi
echo "clang not found: running the standalone mutation loop (fuzz/fuzz_main.c)" >&2
cmake -S "$here" -B "$build" -DGGRT_FUZZ=ON -DGGRT_BUILD_TESTS=OFF -DGGRT_BUILD_BENCH=OFF \
  >/dev/null
cmake --build "$build" >/dev/null
mkdir -p "$build/seeds"
"$build/make_seeds" "$build/seeds"
exec "$build/fuzz_load_standalone" -seed="$seed" -max_total_time="$seconds" "$build/seeds"
