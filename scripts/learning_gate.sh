#!/usr/bin/env bash
# The learning gate (CI): trains the quick preset from scratch, then evaluates its best policy
# deterministically under the thesis' rules (final protocol: full lift height, arm-stuck failure
# on) on episodes whose seeds neither training (random u64 seeds) nor best-policy selection
# (run.eval_seed, 1,000,000..) used, and fails when the success rate is below the threshold.
#
#   scripts/learning_gate.sh            after cargo build --release --workspace
#
# Environment: LG_GATE_SEED (0), LG_GATE_EPISODES (200), LG_GATE_THRESHOLD (see below),
#              LG_GATE_RUN_ID (gate), LG_GATE_JSON (where the evaluation report goes).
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
REPORT=${LG_GATE_JSON:-$RUN_DIR/gate-evaluation.json}
BIN=target/release

for b in lunar-grasp actor; do
  [[ -x $BIN/$b ]] || { echo "learning gate: $BIN/$b missing; build with cargo build --release --workspace" >&2; exit 2; }
done

rm -rf "$RUN_DIR"
t0=$SECONDS
"$BIN"/lunar-grasp train --run-id "$RUN_ID" --seed "$SEED" --quiet
train_s=$((SECONDS - t0))

best=$RUN_DIR/checkpoints/best
[[ -f $best/policy.safetensors ]] || { echo "learning gate: FAIL: the run kept no best policy ($best)" >&2; exit 1; }

t1=$SECONDS
"$BIN"/actor --config configs/quick.toml eval --checkpoint "$best" --episodes "$EPISODES" \
  --seed "$EVAL_SEED" --json >"$REPORT"
eval_s=$((SECONDS - t1))

python3 - "$REPORT" "$THRESHOLD" "$SEED" "$train_s" "$eval_s" <<'PY'
import json, sys
path, threshold, seed, train_s, eval_s = sys.argv[1], float(sys.argv[2]), *sys.argv[3:]
r = json.load(open(path))
if r["protocol"] != "final" or r["arm_stuck"]["steps"] != 20:
    sys.exit(f"learning gate: FAIL: not judged under the thesis' rules: {r['protocol']}, {r['arm_stuck']}")
s = r["success_rate"]
lo, hi = s["ci95"]
verdict = "pass" if s["value"] >= threshold else "FAIL"
print(
    f"learning gate: {verdict}: success {s['value']:.3f} [{lo:.3f}, {hi:.3f}] on {r['episodes']} unseen "
    f"episodes (seeds {r['seed']}..), threshold {threshold:.2f}; training seed {seed}, "
    f"train {train_s} s, eval {eval_s} s; stages reach {r['stage_rates']['reach']['value']:.2f} "
    f"touch {r['stage_rates']['touch']['value']:.2f} grasp {r['stage_rates']['grasp']['value']:.2f}; "
    f"differs from the thesis: {', '.join(r['differs_from_thesis']) or 'nothing'}"
)
sys.exit(0 if verdict == "pass" else 1)
PY
