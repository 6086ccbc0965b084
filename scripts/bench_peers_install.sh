#!/usr/bin/env bash
# Installs the peers scripts/bench.py measures, each into its own virtual environment under
# .bench/ (from PyPI; the benches download nothing when they run):
#   .bench/sb3       sb3-contrib 2.9.2 and ocnn 2.3.3 over the system torch of scripts/setup.sh
#                    (--system-site-packages; ocnn without its dependencies, which would
#                    replace that torch)
#   .bench/reverb    dm-reverb 0.14.0 + tensorflow-cpu 2.15.0 (the TF its wheel links against;
#                    `dm-reverb[tensorflow]` asks for tensorflow ~=2.15.0) + numpy<2 (TF 2.15)
#                    about 1.3 GB
#   .bench/pybullet  pybullet 3.2.7 (manylinux wheel) + numpy, about 0.4 GB
# Idempotent: a venv whose imports already work is left as it is.
# Needs Python 3.11 (the wheels are cp311); PYTHON=... picks the interpreter, BENCH_DIR=...
# the folder (default .bench in the repository root).
set -euo pipefail

cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
BENCH_DIR=${BENCH_DIR:-.bench}

# venv DIR IMPORT_CHECK PACKAGE...
venv() {
  local dir=$1 check=$2 site=()
  shift 2
  if [[ $1 == --system-site-packages ]]; then
    site=(--system-site-packages)
    shift
  fi
  if [[ -x $dir/bin/python ]] && "$dir/bin/python" -c "$check" >/dev/null 2>&1; then
    echo "$dir: ready (skipped)"
    return
  fi
  echo "$dir: installing $*"
  "$PYTHON" -m venv ${site[@]+"${site[@]}"} "$dir"
  "$dir/bin/pip" install --quiet --upgrade pip
  "$dir/bin/pip" install --quiet "$@"
  "$dir/bin/python" -c "$check"
  echo "$dir: ready"
}

mkdir -p "$BENCH_DIR"
venv "$BENCH_DIR/sb3" "import sb3_contrib, torch" --system-site-packages sb3-contrib==2.9.2 packaging
# (ocnn imports torchvision at import time; scripts/ocnn_octree_bench.py stubs it, so look it up only)
if ! "$BENCH_DIR/sb3/bin/python" -c "import importlib.util as u, sys; sys.exit(u.find_spec('ocnn') is None)" >/dev/null 2>&1; then
  "$BENCH_DIR/sb3/bin/pip" install --quiet --no-deps ocnn==2.3.3
fi
venv "$BENCH_DIR/reverb" "import reverb, tensorflow" \
  dm-reverb==0.14.0 tensorflow-cpu==2.15.0 'numpy<2'
venv "$BENCH_DIR/pybullet" "import pybullet, pybullet_data, numpy" \
  pybullet==3.2.7 numpy
