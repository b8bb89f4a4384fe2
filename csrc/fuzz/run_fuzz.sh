#!/usr/bin/env bash
# Bounded libFuzzer run over the greedygp_rt loader (+ prediction of files that load).
#   csrc/fuzz/run_fuzz.sh [SECONDS]      (default 300; needs clang with libFuzzer)
# Exit status 0: no crash, sanitizer report or harness failure in that time.
set -euo pipefail
seconds="${1:-300}"
here="$(cd "$(dirname "$0")/.." && pwd)"
build="$here/build-fuzz"
cmake -S "$here" -B "$build" -DCMAKE_C_COMPILER=clang -DGGRT_FUZZ=ON \
  -DGGRT_BUILD_TESTS=OFF -DGGRT_BUILD_BENCH=OFF >/dev/null
cmake --build "$build" >/dev/null
mkdir -p "$build/seeds" "$build/corpus"
"$build/make_seeds" "$build/seeds"
cd "$build"
exec ./fuzz_load -max_total_time="$seconds" -max_len=16384 -rss_limit_mb=2048 \
  -print_final_stats=1 corpus seeds
