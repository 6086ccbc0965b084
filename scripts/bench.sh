#!/usr/bin/env bash
# One benchmark command: installs the peers (offline-safe: PyPI only), builds the release
# binaries, then reruns every performance row of the README with its peer at its best,
# alternated in one run, and prints the rows in the README's form with the machine and date.
# Run it on an otherwise idle machine (no training run or build beside it).
#
#   bash scripts/bench.sh [--rounds N] [--only sim,tqc,octree,replay_shm,replay_grpc] [--json F]
#
# Peers, each in its own virtual environment under .bench/ (gitignored): sb3-contrib 2.9.2 and
# ocnn 2.3.3 over the torch of scripts/setup.sh (.bench/sb3), Reverb 0.14 with TensorFlow
# (.bench/reverb), PyBullet 3.2.7 (.bench/pybullet).
set -euo pipefail
cd "$(dirname "$0")/.."

bash scripts/setup.sh
bash scripts/bench_peers_install.sh
cargo build --release --workspace
python3 scripts/bench.py "$@"
