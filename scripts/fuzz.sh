#!/usr/bin/env bash
# Runs each fuzz target (fuzz/fuzz_targets) for a set time and prints executions and crashes.
# Not part of CI (CI runs scripts/ci_fuzz.sh: a build and a fixed number of runs). See docs/fuzzing.md.
#
#   scripts/fuzz.sh [SECONDS] [TARGET...]     default: 60 s for every target
#
# Environment: SANITIZER=none|address (default none: safe Rust, twice the speed),
#              FUZZ_ARGS="..." extra libFuzzer flags (e.g. "-jobs=2 -workers=2"),
#              BUILD_ARGS="..." extra cargo-fuzz build flags (e.g. "-O": no debug assertions
#              or overflow checks, like the shipped release build).
# Needs cargo-fuzz (`cargo install cargo-fuzz`). The toolchain is stable: RUSTC_BOOTSTRAP=1 lets
# it accept the nightly-only flags cargo-fuzz passes (-Zsanitizer, sanitizer-coverage passes).
# Exits 1 when a target crashed; the input is saved under fuzz/artifacts/<target>/.
set -euo pipefail

SECS=${1:-60}
[[ $# -gt 0 ]] && shift
SANITIZER=${SANITIZER:-none}
cd "$(dirname "$0")/../fuzz"
export RUSTC_BOOTSTRAP=1

if ! cargo fuzz --version >/dev/null 2>&1; then
  echo "error: cargo-fuzz missing; install it with: cargo install cargo-fuzz" >&2
  exit 2
fi
if [[ $# -gt 0 ]]; then targets=("$@"); else mapfile -t targets < <(cargo fuzz list); fi

# shellcheck disable=SC2086
cargo fuzz build -s "$SANITIZER" ${BUILD_ARGS:-}

summary=()
failed=0
for t in "${targets[@]}"; do
  mkdir -p "corpus/$t" "artifacts/$t"
  # New inputs go to corpus/<t> (ignored by git); the committed seeds are read only.
  dirs=("corpus/$t")
  [[ -d "seeds/$t" ]] && dirs+=("seeds/$t")
  extra=()
  [[ $t == config_parse ]] && extra+=("-dict=config.dict")
  log="artifacts/$t.log"
  echo "== $t: ${SECS} s (log: fuzz/$log)"
  set +e
  # shellcheck disable=SC2086
  cargo fuzz run -s "$SANITIZER" ${BUILD_ARGS:-} "$t" "${dirs[@]}" -- \
    -max_total_time="$SECS" -timeout=10 -rss_limit_mb=2048 -print_final_stats=1 \
    "${extra[@]}" ${FUZZ_ARGS:-} >"$log" 2>&1
  rc=$?
  set -e
  execs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$log" | grep -o '[0-9]*$' | tail -1)
  rate=$(grep -o 'stat::average_exec_per_sec: *[0-9]*' "$log" | grep -o '[0-9]*$' | tail -1)
  cov=$(grep -o 'cov: [0-9]*' "$log" | tail -1 | grep -o '[0-9]*')
  status=ok
  if [[ $rc -ne 0 ]]; then
    status="CRASH (exit $rc): $(ls -t "artifacts/$t" 2>/dev/null | head -1)"
    failed=1
    grep -m1 -A3 "panicked at" "$log" || tail -20 "$log"
  fi
  summary+=("$(printf '%-18s %10s execs %8s/s  cov %6s  %s' "$t" "${execs:-?}" "${rate:-?}" "${cov:-?}" "$status")")
done

echo
printf '%s\n' "${summary[@]}"
exit $failed
