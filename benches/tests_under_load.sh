#!/usr/bin/env bash
# The README's test command on a busy machine that lacks the wide kernels: a debug build of
# this crate runs beside it (into its own target folder) and GUIDED_STEREO_ISA=avx2 caps the
# kernels at what an AVX2-only CPU runs. Prints each test's time (libtest --report-time,
# allowed on stable through RUSTC_BOOTSTRAP) and the slowest ten.
# Usage (repository root): bash benches/tests_under_load.sh [OUT_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-/tmp/tests_under_load}
mkdir -p "$out"
cargo test --release --workspace --features ndarray --no-run
CARGO_TARGET_DIR="$out/load-target" cargo build --workspace --features ndarray \
    > "$out/load_build.log" 2>&1 &
load=$!
trap 'kill $load 2>/dev/null || true' EXIT
sleep 30
start=$(date +%s)
RUSTC_BOOTSTRAP=1 GUIDED_STEREO_ISA=avx2 cargo test --release --workspace --features ndarray \
    -- -Z unstable-options --report-time 2>&1 | tee "$out/tests.txt" | grep -E "test result|FAILED"
echo "tests took $(( $(date +%s) - start )) s; the build beside them was $(kill -0 $load 2>/dev/null && echo still running || echo done)"
grep -o "^test .*<[0-9.]*s>" "$out/tests.txt" \
    | sed -E 's/^test (.*) \.\.\. [A-Za-z]+ <([0-9.]*)s>/\2 s  \1/' | sort -rn | head -10
