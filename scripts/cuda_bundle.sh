#!/usr/bin/env bash
# Builds, on this (CPU) machine, the binaries that scripts/cuda_check.sh runs on a bare, offline
# GPU machine whose python3 holds PyTorch $TORCH_VERSION (+$TORCH_CUDA) but no Rust toolchain.
#
# tch 0.26 is written for libtorch 2.13 and its C++ shim does not compile against 2.11's headers
# (ops added since), so the bundle is built with the tch of that libtorch ($TCH_VERSION: same API
# for this project) against the libtorch inside the PyPI wheel of $TORCH_VERSION (downloaded
# once, headers and libraries only), and on the GPU machine loads that machine's own copy of the
# same libraries (LD_LIBRARY_PATH; CUDA's come through libtorch's RPATH). CUDA's runtime
# libraries are not on this machine, so the link allows libtorch's undefined symbols. The learner
# opens libtorch_cuda.so itself when asked for CUDA (learner/src/device.rs).
#
# Output: $BUNDLE (default .cuda-bundle/, git-ignored): bin/{lunar-grasp,learner,actor,replay}
# (stripped) and BUILD (the commit, libtorch version, date). The device tool carries it:
#   run(command="bash scripts/cuda_check.sh", carry=[".cuda-bundle"], timeout_s=540)
set -euo pipefail
cd "$(dirname "$0")/.."
repo=$PWD

TORCH_VERSION=${TORCH_VERSION:-2.11.0}
TORCH_CUDA=${TORCH_CUDA:-cu130}
TCH_VERSION=${TCH_VERSION:-0.24.0} # tch for libtorch $TORCH_VERSION
CACHE=${CACHE:-$HOME/.cache/lunar-grasp/cuda-torch-$TORCH_VERSION}
BUNDLE=${BUNDLE:-$repo/.cuda-bundle}
PYTHON=${PYTHON:-python3}
log() { echo "cuda_bundle: $*" >&2; }

# 1. libtorch $TORCH_VERSION: the wheel's torch/include and torch/lib (about 1 GB unpacked).
libtorch=$CACHE/wheel/torch
if [ ! -f "$libtorch/lib/libtorch_cuda.so" ]; then
  mkdir -p "$CACHE/wheel"
  log "downloading the torch==$TORCH_VERSION wheel (about 530 MB; CPython 3.12, manylinux_2_28)"
  "$PYTHON" -m pip download --quiet --disable-pip-version-check --no-deps --only-binary=:all: \
    --python-version 3.12 --implementation cp --platform manylinux_2_28_x86_64 \
    -d "$CACHE/wheel" "torch==$TORCH_VERSION"
  wheel=$(ls "$CACHE"/wheel/torch-"$TORCH_VERSION"-*.whl)
  (cd "$CACHE/wheel" && unzip -q -o "$wheel" 'torch/include/*' 'torch/lib/*' 'torch/version.py')
  rm -f "$wheel"
fi
wheel_version=$(sed -n "s/^__version__ = '\(.*\)'/\1/p" "$libtorch/version.py")
[ "$wheel_version" = "$TORCH_VERSION+$TORCH_CUDA" ] ||
  { log "error: the wheel is torch $wheel_version, expected $TORCH_VERSION+$TORCH_CUDA"; exit 1; }

# 2. A copy of the working tree (committed and uncommitted files) with tch $TCH_VERSION and without
# .cargo/config.toml's LIBTORCH_USE_PYTORCH (python3's torch, 2.13 here): torch-sys takes $LIBTORCH.
src=$CACHE/src
rm -rf "$src" && mkdir -p "$src"
git ls-files --cached --others --exclude-standard -z | tar --null -T - -c | tar -x -C "$src"
rm -f "$src/.cargo/config.toml"
sed -i -E "s/^(tch|torch-sys) = \"[0-9.]+\"/\1 = \"=$TCH_VERSION\"/" "$src/Cargo.toml"
grep -q "^tch = \"=$TCH_VERSION\"" "$src/Cargo.toml" || { log "error: no tch entry in Cargo.toml"; exit 1; }

# 3. The binaries, in a target folder of their own (incremental on a rerun).
log "building against libtorch $wheel_version (about 8 minutes the first time)"
(
  cd "$src"
  env -u LIBTORCH_USE_PYTORCH \
    LIBTORCH="$libtorch" LIBTORCH_BYPASS_VERSION_CHECK=1 \
    RUSTFLAGS="-C link-arg=-Wl,--allow-shlib-undefined" \
    CARGO_TARGET_DIR="$CACHE/target" \
    cargo build --release --workspace --bins --quiet
)

# 4. The bundle.
rm -rf "$BUNDLE" && mkdir -p "$BUNDLE/bin"
for b in lunar-grasp learner actor replay; do
  strip -o "$BUNDLE/bin/$b" "$CACHE/target/release/$b"
done
{
  echo "commit $(git rev-parse HEAD)$(git diff --quiet HEAD || echo ' (with uncommitted changes)')"
  echo "torch $wheel_version"
  echo "built $(date -u +%FT%TZ) on $(uname -m), glibc $(ldd --version | head -1 | awk '{print $NF}')"
} > "$BUNDLE/BUILD"
size=$(du -sm "$BUNDLE" | cut -f1)
log "bundle: $BUNDLE ($size MiB): $(tr '\n' ';' < "$BUNDLE/BUILD")"
[ "$size" -le 56 ] || { log "error: $size MiB is over what the device tool carries beside the tree (56)"; exit 1; }
