#!/usr/bin/env bash
# The measurements behind docs/scaling.md (run on an idle machine after
# `cargo build --release --workspace`; about 15 minutes on 2 cores):
#   1. bytes per transition and the service's top throughput for each frame kind (octree, point
#      cloud, flat state) on both transports: `replay bench`, 4 actor threads;
#   2. the replay service's CPU per 1k inserts/s and per sampled batch: `replay soak` (gRPC, the
#      real `replay serve` as a child) at 4, 16, 64 and 256 simulated actors of 20 transitions/s,
#      and twice the sampling at 64, fitted by least squares;
#   3. what each preset's learner consumes: `learner bench --config` (gradient steps/s) over the
#      preset's gradient steps per env step, and what one actor produces: `actor bench`.
# Writes every report as JSON lines to $OUT (target/scaling.jsonl) and prints the tables.
#
#   bash scripts/scaling.sh [--quick]      (--quick: shorter soaks, for a smoke test)
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=target/release
OUT=${OUT:-target/scaling.jsonl}
SOAK_POST_S=40
[[ ${1:-} == --quick ]] && SOAK_POST_S=6
for b in replay learner actor; do
  [[ -x $BIN/$b ]] || { echo "scaling: $BIN/$b missing; cargo build --release --workspace" >&2; exit 2; }
done
: >"$OUT"
log() { echo "[scaling $(date +%T)] $*" >&2; }
record() { # record KIND JSON...: one line of $OUT
  local kind=$1
  shift
  python3 -c 'import json, sys; d = json.loads(sys.argv[2]); d["kind"] = sys.argv[1]; print(json.dumps(d))' "$kind" "$*" >>"$OUT"
}

# 1. Frame kinds: bytes and top throughput, both transports.
for frame in octree points state; do
  for transport in iceoryx2 grpc; do
    log "replay bench --frame $frame --transport $transport"
    record bench "$("$BIN"/replay bench --frame "$frame" --transport "$transport" --actors 4 --seconds 4 --json)"
  done
done

# 2. The service's CPU against inserts and samples (4,000-item table, min size 1,000).
soak() { # soak ACTORS SAMPLES_PER_INSERT FRAME
  local fill_s duration
  fill_s=$(python3 -c "print(int(4000 / ($1 * 20)) + 2)")
  duration=$((fill_s + SOAK_POST_S))
  log "replay soak --actors $1 --samples-per-insert $2 --frame $3 (${duration} s)"
  record soak "$("$BIN"/replay soak --actors "$1" --rate 20 --frame "$3" --capacity 4000 \
    --min-size-to-sample 1000 --samples-per-insert "$2" --duration "$duration" --interval 2 --json |
    python3 -c 'import json, sys; r = json.load(sys.stdin); print(json.dumps({"args": r["args"], "summary": r["summary"]}))')"
}
for actors in 4 16 64 256; do soak "$actors" 2 octree; done
soak 64 4 octree
soak 64 2 state

# 3. Learners and actors per preset.
for preset in quick vision_fast octree_e2e baseline; do
  log "learner bench --config configs/$preset.toml; actor bench"
  learner_cfg=configs/$preset.toml
  if grep -q '^observation = "estimated_state"' "$learner_cfg"; then
    # Its learner trains on flat frames: the same agent on the true state (4 values fewer).
    learner_cfg=configs/scaling-$preset-learner.toml
    sed -e 's/^observation = "estimated_state"/observation = "state"/' -e '/^perception = /d' \
      -e '/^privileged_critic = /d' "configs/$preset.toml" >"$learner_cfg"
  fi
  record learner "$("$BIN"/learner bench --config "$learner_cfg" --steps 100 --octree-steps 0 --config-steps 60 --json |
    python3 -c 'import json, sys; r = json.load(sys.stdin); r["preset"] = sys.argv[1]; print(json.dumps(r))' "$preset")"
  rm -f "configs/scaling-$preset-learner.toml"
  record actor "$("$BIN"/actor --config "configs/$preset.toml" bench --steps 400 --json |
    python3 -c 'import json, sys; r = json.load(sys.stdin); r["preset"] = sys.argv[1]; print(json.dumps(r))' "$preset")"
done

python3 scripts/scaling_tables.py "$OUT"
