#!/usr/bin/env bash
# Makes a fresh machine ready to build and run the project:
# the PyTorch wheel whose libtorch tch 0.26 links against (torch 2.13.0), and a Rust toolchain check.
# Idempotent: re-running it on a ready machine takes a second.
set -euo pipefail

TORCH_VERSION=2.13.0
PYTHON=${PYTHON:-python3}

have_torch() {
  "$PYTHON" - <<PY 2>/dev/null
import importlib.metadata as m, sys
sys.exit(0 if m.version("torch").split("+")[0] == "$TORCH_VERSION" else 1)
PY
}

if ! command -v cargo >/dev/null; then
  echo "error: cargo not found; install Rust (rustup) first" >&2
  exit 1
fi

if ! command -v "$PYTHON" >/dev/null; then
  echo "installing python3 (Debian)" >&2
  apt-get update -qq && apt-get install -y -qq python3 python3-pip >/dev/null
fi

if have_torch; then
  echo "torch $TORCH_VERSION present"
else
  echo "installing torch==$TORCH_VERSION from PyPI (about 5 GB, ~70 s)" >&2
  "$PYTHON" -m pip install --quiet --disable-pip-version-check "torch==$TORCH_VERSION"
fi

# `learner plot` draws its labels with DejaVu Sans.
if [ ! -f /usr/share/fonts/truetype/dejavu/DejaVuSans.ttf ] && command -v apt-get >/dev/null; then
  echo "installing fonts-dejavu-core (Debian) for learner plot" >&2
  apt-get update -qq && apt-get install -y -qq fonts-dejavu-core >/dev/null || echo "warning: no DejaVu font; learner plot will fail" >&2
fi
