#!/usr/bin/env bash
# The learning gate (CI): trains the quick preset from scratch, then evaluates its best policy
# deterministically under the thesis' rules (final protocol: full lift height, arm-stuck failure
# on) on episodes whose seeds neither training (random u64 seeds) nor best-policy selection
# (run.eval_seed, 1,000,000..) used, and fails when the success rate is below the threshold.
#
#   scripts/learning_gate.sh            after cargo build --release --workspace
#
# Environment: LG_GATE_SEED (0), LG_GATE_EPISODES (200), LG_GATE_THRESHOLD (see below),
#              LG_GATE_RUN_ID (gate: runs are runs/gate-s<seed>), LG_GATE_JSON_STEM (evaluation
#              reports <stem>-s<seed>.json; default runs/<run id>-evaluation).
# The threshold is set from the measured spread of the preset (docs/benchmarks.md, "The
# learning gate"): 8 runs of the preset scored 0.61-0.905 there (the lowest under heavy load),
# random actions 0.00.
set -euo pipefail
cd "$(dirname "$0")/.."

SEED=${LG_GATE_SEED:-0}
EPISODES=${LG_GATE_EPISODES:-200}
THRESHOLD=${LG_GATE_THRESHOLD:-0.50}
RUN_ID=${LG_GATE_RUN_ID:-gate}
EVAL_SEED=7000000
RUN_DIR=runs/$RUN_ID
REPORT_STEM=${LG_GATE_JSON_STEM:-runs/$RUN_ID-evaluation}
BIN=target/release

for b in lunar-grasp actor; do
  [[ -x $BIN/$b ]] || { echo "learning gate: $BIN/$b missing; build with cargo build --release --workspace" >&2; exit 2; }
done

# gate_run SEED: trains the preset with SEED, evaluates its best policy and judges it (exit 1: below
# the threshold, 2: the run kept no policy or was not judged under the thesis' rules).
gate_run() {
  local seed=$1 run_dir=$RUN_DIR-s$1 report=$REPORT_STEM-s$1.json t0 train_s t1 eval_s
  rm -rf "$run_dir"
  t0=$SECONDS
  "$BIN"/lunar-grasp train --run-id "$RUN_ID-s$seed" --seed "$seed" --quiet
  train_s=$((SECONDS - t0))
  local best=$run_dir/checkpoints/best
  [[ -f $best/policy.safetensors ]] || { echo "learning gate: FAIL: the run kept no best policy ($best)" >&2; return 2; }
  t1=$SECONDS
  "$BIN"/actor --config configs/quick.toml eval --checkpoint "$best" --episodes "$EPISODES" \
    --seed "$EVAL_SEED" --json >"$report"
  eval_s=$((SECONDS - t1))
  python3 - "$report" "$THRESHOLD" "$seed" "$train_s" "$eval_s" <<'PY'
import json, sys
path, threshold, seed, train_s, eval_s = sys.argv[1], float(sys.argv[2]), *sys.argv[3:]
r = json.load(open(path))
if r["protocol"] != "final" or r["arm_stuck"]["steps"] != 20:
    print(f"learning gate: FAIL: not judged under the thesis' rules: {r['protocol']}, {r['arm_stuck']}")
    sys.exit(2)
s = r["success_rate"]
lo, hi = s["ci95"]
verdict = "pass" if s["value"] >= threshold else "below the threshold"
print(
    f"learning gate: training seed {seed}: {verdict}: success {s['value']:.3f} [{lo:.3f}, {hi:.3f}] on "
    f"{r['episodes']} unseen episodes (seeds {r['seed']}..), threshold {threshold:.2f}; "
    f"train {train_s} s, eval {eval_s} s; stages reach {r['stage_rates']['reach']['value']:.2f} "
    f"touch {r['stage_rates']['touch']['value']:.2f} grasp {r['stage_rates']['grasp']['value']:.2f}; "
    f"differs from the thesis: {', '.join(r['differs_from_thesis']) or 'nothing'}"
)
sys.exit(0 if s["value"] >= threshold else 1)
PY
}

# One run's success varies with the processes' timing (0.555-0.905 for seed 0 on one machine):
# a run below the threshold gets one more training seed, and the gate fails only when both do.
# A broken learner (success near 0) fails both; a healthy one fails both with probability
# ~(share of healthy runs below the threshold)^2.
rc=0
gate_run "$SEED" || rc=$?
if ((rc == 1)); then
  echo "learning gate: seed $SEED below the threshold; training seed $((SEED + 1)) to tell bad luck from a regression" >&2
  rc=0
  gate_run $((SEED + 1)) || rc=$?
fi
((rc == 0)) && echo "learning gate: pass" || echo "learning gate: FAIL"
exit "$rc"
