#!/usr/bin/env bash
# The README's test command on a busy machine that lacks the wide kernels: a debug build of
# this crate runs beside the tests (into its own target folder) and GUIDED_STEREO_ISA=avx2
# caps the kernels at what an AVX2-only CPU runs. Prints each test's time (libtest's
# --report-time, allowed on stable by RUSTC_BOOTSTRAP=1 given to the test binaries only: given
# to cargo it would rebuild everything) and the slowest ten.
# Usage (repository root): bash benches/tests_under_load.sh [OUT_DIR [TEST_FILTER...]]
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-/tmp/tests_under_load}
shift || true
mkdir -p "$out"
# The README's test build, then its test executables.
mapfile -t bins < <(cargo test --release --workspace --features ndarray --no-run \
    --message-format=json 2>/dev/null | python3 -c '
import json, sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m.get("executable") and m["profile"]["test"]:
        print(m["executable"])')
# In its own process group, so that the end stops its compilers too.
CARGO_TARGET_DIR="$out/load-target" setsid cargo build --workspace --features ndarray \
    > "$out/load_build.log" 2>&1 &
load=$!
trap 'kill -- -$load 2>/dev/null || true' EXIT
sleep 30
start=$(date +%s)
rc=0
: > "$out/tests.txt"
for b in "${bins[@]}"; do
    RUSTC_BOOTSTRAP=1 GUIDED_STEREO_ISA=avx2 "$b" -Z unstable-options --report-time "$@" \
        >> "$out/tests.txt" 2>&1 || rc=1
done
grep -E "^test result|FAILED" "$out/tests.txt" || true
echo "tests took $(( $(date +%s) - start )) s; the build beside them was $(kill -0 $load 2>/dev/null && echo still running || echo done)"
grep -o "^test .*<[0-9.]*s>" "$out/tests.txt" \
    | sed -E 's/^test (.*) \.\.\. [A-Za-z]+ <([0-9.]*)s>/\2 s  \1/' | sort -rn | head -10
exit $rc
