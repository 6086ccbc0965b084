#!/usr/bin/env bash
# Builds the binaries on the host and the three images from them:
#   lunar-grasp/replay, lunar-grasp/learner, lunar-grasp/actor   (tags :latest and :<git short sha>)
# Steps: base image (deploy/base-image.sh) -> cargo build --release -> stage the context under
# target/deploy/context (binaries, libtorch closure from ldd) -> docker build --target X -> check
# inside each image that every shared library resolves and that replay carries no libtorch.
#
# Env: SKIP_CARGO=1 (use the binaries already in target/release; replay's must be built without
#      actor/learner in the same cargo invocation, see below), TORCH_BINS_BUILT=1 (learner and
#      actor in target/release are current, e.g. from `cargo build --release --workspace`: build
#      only the torch-free replay and launcher; CI does this), IMAGE_PREFIX (lunar-grasp),
#      STRIP=0 (keep debug info and libtorch's symbol tables),
#      TORCH_CLOSURE_EXTRA="ELF ..." (more roots for the libtorch closure, e.g. for testing).
set -euo pipefail

ROOT=$(cd "$(dirname "$0")/.." && pwd)
cd "$ROOT"
IMAGE_PREFIX=${IMAGE_PREFIX:-lunar-grasp}
BASE_IMAGE=${BASE_IMAGE:-$IMAGE_PREFIX/base:bookworm}
CTX=$ROOT/target/deploy/context
SERVICES=(replay learner actor)
TORCH_SERVICES=(learner actor)
STRIP=${STRIP:-1}
export DOCKER_BUILDKIT=0 # the engine has no buildx; the classic builder is what works here
tag=$(git rev-parse --short HEAD 2>/dev/null || echo dev)

log() { echo "[build-images] $*" >&2; }
t0=$SECONDS
phase() { log "$1: $((SECONDS - t_phase)) s"; t_phase=$SECONDS; }
t_phase=$SECONDS

BASE_IMAGE=$BASE_IMAGE bash deploy/base-image.sh
phase "base image"

if [[ ${SKIP_CARGO:-0} != 1 ]]; then
  bash scripts/setup.sh
  # actor and learner link libtorch (through the nets crate); replay never does. The launcher's
  # `experiment` command (default feature) needs the learner crate: the images' launcher is
  # built without it, so it links no libtorch either.
  if [[ ${TORCH_BINS_BUILT:-0} != 1 ]]; then cargo build --release --locked -p learner -p actor --bins; fi
  cargo build --release --locked -p replay -p lunar-grasp --no-default-features --bins
  phase "cargo build --release"
fi

# --- stage the build context ------------------------------------------------------------------
mkdir -p "$CTX/bin" "$CTX/torch-lib"
cp deploy/healthcheck.sh "$CTX/healthcheck.sh"
cp deploy/actor-entrypoint.sh "$CTX/actor-entrypoint.sh"
# The presets and the files they name (weights), bundled at /etc/lunar-grasp/configs.
rm -rf "$CTX/configs"
cp -r configs "$CTX/configs"
rm -f "$CTX/bin/lunar-grasp"
bins=("${SERVICES[@]}")
[[ -x target/release/lunar-grasp ]] && bins+=(lunar-grasp) # the launcher: status client in replay's image
for s in "${bins[@]}"; do
  [[ -x target/release/$s ]] || { log "missing target/release/$s"; exit 1; }
  if [[ $STRIP == 1 ]]; then
    strip --strip-debug -o "$CTX/bin/$s.tmp" "target/release/$s"
  else
    cp "target/release/$s" "$CTX/bin/$s.tmp"
  fi
  mv "$CTX/bin/$s.tmp" "$CTX/bin/$s"
done

# libtorch's closure: every library the torch-linked binaries load that is not a system library
# (the wheel's torch/lib and the nvidia/* libraries reached through libtorch_cpu's RPATH). System
# libraries must come from the base image; the in-image ldd check below proves they do.
torch_lib=$(python3 -c 'import os, torch; print(os.path.join(os.path.dirname(torch.__file__), "lib"))' 2>/dev/null || true)
roots=()
for s in "${TORCH_SERVICES[@]}"; do roots+=("target/release/$s"); done
# shellcheck disable=SC2206 # a word list by design
roots+=(${TORCH_CLOSURE_EXTRA:-})
declare -A closure=()
for elf in "${roots[@]}"; do
  while read -r soname path; do
    [[ $path == not ]] && { log "$elf: $soname not found (is torch installed? bash scripts/setup.sh)"; exit 1; }
    case $path in /lib/* | /lib64/* | /usr/lib/* | /usr/lib64/*) continue ;; esac
    closure[$soname]=$path
  done < <(LD_LIBRARY_PATH=${torch_lib:+$torch_lib} ldd "$elf" | awk '$2 == "=>" { print $1, $3 }')
done
wanted=" ${!closure[*]} "
for f in "$CTX"/torch-lib/*; do # drop libraries no longer needed
  [[ -e $f && $wanted != *" $(basename "$f") "* ]] && rm -f "$f"
done
for soname in "${!closure[@]}"; do
  src=$(readlink -f "${closure[$soname]}")
  dst=$CTX/torch-lib/$soname
  # Re-stage only when the source changed, so the COPY layer's checksum (and cache) stays stable.
  if [[ ! -e $dst || $src -nt $dst ]]; then
    if [[ $STRIP == 1 ]]; then strip --strip-unneeded -o "$dst.tmp" "$src"; else cp "$src" "$dst.tmp"; fi
    touch -r "$src" "$dst.tmp"
    mv "$dst.tmp" "$dst"
  fi
done
if [[ ${#closure[@]} == 0 ]]; then
  log "warning: learner/actor link no libtorch (placeholder binaries?): the torch layer is empty"
else
  log "libtorch closure: ${!closure[*]} ($(du -sh "$CTX/torch-lib" | cut -f1))"
  [[ -z ${closure[libtorch_cuda.so]:-} ]] ||
    log "warning: a binary links libtorch_cuda.so: the images carry CUDA libraries (GBs) for CPU work"
fi
phase "stage context"

# --- build ------------------------------------------------------------------------------------
for s in "${SERVICES[@]}"; do
  docker build --quiet --build-arg "BASE_IMAGE=$BASE_IMAGE" --target "$s" \
    -t "$IMAGE_PREFIX/$s:latest" -t "$IMAGE_PREFIX/$s:$tag" -f deploy/Dockerfile "$CTX" >/dev/null
  phase "docker build $s"
done

# --- check inside the images ------------------------------------------------------------------
for s in "${SERVICES[@]}"; do
  img=$IMAGE_PREFIX/$s:latest
  missing=$(docker run --rm --network none --entrypoint bash "$img" -c \
    'for f in /usr/local/bin/'"$s"' /opt/libtorch/lib/*.so*; do [[ -e $f ]] && ldd "$f"; done' |
    grep 'not found' || true)
  [[ -z $missing ]] || { log "$img: unresolved libraries:"$'\n'"$missing"; exit 1; }
done
if docker run --rm --network none --entrypoint bash "$IMAGE_PREFIX/replay:latest" -c \
  'for f in /usr/local/bin/*; do ldd "$f" 2>/dev/null || true; done' | grep -cE 'libtorch|libc10' >/dev/null; then
  log "replay links libtorch; it must not"
  exit 1
fi
phase "check images"

docker image ls --format '{{.Repository}}:{{.Tag}}\t{{.Size}}' | grep "^$IMAGE_PREFIX/.*:latest" >&2 || true
log "total: $((SECONDS - t0)) s"
