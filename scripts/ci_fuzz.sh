#!/usr/bin/env bash
# CI's fuzz smoke test (.ci/run): builds every fuzz target (fuzz/fuzz_targets) with libFuzzer's
# instrumentation and runs each for a fixed number of executions from its seeds (fuzz/seeds).
# Exits non-zero on a build failure, a target missing from fuzz/Cargo.toml, or a crash (the
# input is saved under fuzz/artifacts/<target>/). See docs/fuzzing.md; scripts/fuzz.sh fuzzes
# for longer (with cargo-fuzz).
#
#   scripts/ci_fuzz.sh [RUNS]      default 10000 executions per target
#
# Environment: FUZZ_SEED (default 1: the same inputs every run), FUZZ_TARGET_DIR (default
# fuzz/target).
# No cargo-fuzz needed: cargo builds the targets with the flags `cargo fuzz build -s none` sets
# (sanitizer coverage, `--cfg fuzzing`, debug assertions and overflow checks), all stable
# compiler options, except its -Ccodegen-units=1 and -Clink-dead-code, which only cost build
# time here.
set -euo pipefail

RUNS=${1:-10000}
SEED=${FUZZ_SEED:-1}
cd "$(dirname "$0")/../fuzz"
t0=$SECONDS
host=$(rustc -vV | sed -n 's/^host: //p')
target_dir=${FUZZ_TARGET_DIR:-$PWD/target}
# `--target` keeps the flags off build scripts and proc macros, as cargo-fuzz does.
RUSTFLAGS="-Cpasses=sancov-module -Cllvm-args=-sanitizer-coverage-level=4 \
-Cllvm-args=-sanitizer-coverage-inline-8bit-counters -Cllvm-args=-sanitizer-coverage-pc-table \
-Cllvm-args=-sanitizer-coverage-trace-compares -Cllvm-args=-sanitizer-coverage-stack-depth \
--cfg fuzzing -Cdebug-assertions ${RUSTFLAGS:-}"
export RUSTFLAGS
echo "== building the fuzz targets ($host, $target_dir)" >&2
cargo build --release --bins --target "$host" --target-dir "$target_dir"
bin_dir=$target_dir/$host/release
t_build=$((SECONDS - t0))

work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
summary=()
failed=0
for src in fuzz_targets/*.rs; do
  t=$(basename "$src" .rs)
  if [[ ! -x $bin_dir/$t ]]; then
    summary+=("$(printf '%-18s NOT BUILT: no [[bin]] for %s in fuzz/Cargo.toml' "$t" "$src")")
    failed=1
    continue
  fi
  # New inputs go to a scratch corpus (listed first); the committed seeds are read only.
  dirs=("$work/corpus-$t")
  mkdir -p "${dirs[0]}" "artifacts/$t"
  seeds=0
  if [[ -d seeds/$t ]]; then
    dirs+=("seeds/$t")
    seeds=$(find "seeds/$t" -type f | wc -l)
  fi
  extra=()
  [[ $t == config_parse ]] && extra+=("-dict=config.dict")
  log=$work/$t.log
  set +e
  "$bin_dir/$t" -runs="$RUNS" -seed="$SEED" -timeout=10 -max_total_time=120 -rss_limit_mb=2048 \
    -print_final_stats=1 -artifact_prefix="artifacts/$t/" ${extra[@]+"${extra[@]}"} "${dirs[@]}" \
    >"$log" 2>&1
  rc=$?
  set -e
  execs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$log" | grep -o '[0-9]*$' | tail -1)
  status=ok
  if [[ $rc -ne 0 ]]; then
    status="CRASH (exit $rc), input in fuzz/artifacts/$t/"
    failed=1
    echo "== $t crashed; the end of its log:" >&2
    tail -40 "$log" >&2
  elif ! grep -q "^Done $RUNS runs" "$log"; then
    status="did not finish $RUNS runs"
    failed=1
    tail -20 "$log" >&2
  fi
  summary+=("$(printf '%-18s %6s seeds %8s execs  %s' "$t" "$seeds" "${execs:-?}" "$status")")
done

printf '%s\n' "${summary[@]}"
echo "fuzz smoke test: build ${t_build} s, total $((SECONDS - t0)) s, $RUNS runs per target, seed $SEED" \
  "-> $( ((failed)) && echo FAILED || echo ok)"
exit $failed
