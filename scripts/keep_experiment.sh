#!/usr/bin/env bash
# Copies the results of an experiment's finished runs — the ones whose final evaluation
# (`final-evaluation.json`, with the steps the policy was trained for) is there — without
# their checkpoints, logs, datasets or secrets: config.toml, final-evaluation.json, tb/ and
# the perception build's stage reports. `lunar-grasp experiment` counts such a run as
# finished and evaluated, so copying the files back into an `--out` directory (the same
# script, the other way) lets an experiment go on from another machine or session.
#   bash scripts/keep_experiment.sh runs/representation-perception docs/experiments/representation-perception
set -euo pipefail

if [ $# -ne 2 ]; then
  echo "usage: $0 EXPERIMENT_DIR DEST_DIR" >&2
  exit 2
fi
src=$1 dest=$2
kept=0
for run in "$src"/*/; do
  run=${run%/}
  report=$run/final-evaluation.json
  if [ ! -f "$report" ] || ! grep -q '"num_timesteps"' "$report"; then
    continue
  fi
  id=$(basename "$run")
  mkdir -p "$dest/$id/tb"
  cp "$report" "$dest/$id/"
  [ -f "$run/config.toml" ] && cp "$run/config.toml" "$dest/$id/"
  cp "$run"/tb/* "$dest/$id/tb/"
  if [ -d "$run/perception" ]; then
    mkdir -p "$dest/$id/perception"
    cp "$run"/perception/*.json "$dest/$id/perception/" 2>/dev/null || true
  fi
  kept=$((kept + 1))
done
for f in experiment.txt experiment.json; do
  [ -f "$src/$f" ] && cp "$src/$f" "$dest/"
done
echo "kept $kept finished run(s) of $src in $dest"
