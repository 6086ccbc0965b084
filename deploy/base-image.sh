#!/usr/bin/env bash
# Builds the local base image that deploy/Dockerfile starts FROM. No registry is reachable from
# these machines, so the image is made from Debian packages: debootstrap (minbase) -> trim -> tar
# -> `docker import`. Idempotent: skips when the tag exists; the rootfs tarball is cached under
# target/deploy/ so a fresh engine re-imports it in seconds.
#
# Usage: deploy/base-image.sh [--force]     (env: BASE_IMAGE, DEBIAN_SUITE, DEBIAN_MIRROR)
set -euo pipefail

ROOT=$(cd "$(dirname "$0")/.." && pwd)
BASE_IMAGE=${BASE_IMAGE:-lunar-grasp/base:bookworm}
DEBIAN_SUITE=${DEBIAN_SUITE:-bookworm}
DEBIAN_MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
CACHE_DIR=$ROOT/target/deploy
TARBALL=$CACHE_DIR/base-$DEBIAN_SUITE.tar
# What the binaries need at run time beyond minbase (which has libc6, libgcc-s1, libstdc++6, bash,
# coreutils): OpenMP for libtorch, CA roots for TLS, tini as PID 1 (signals, zombie reaping).
PACKAGES=libgomp1,ca-certificates,tini

force=0
[[ ${1:-} == --force ]] && force=1
start=$SECONDS
log() { echo "[base-image] $*" >&2; }

if [[ $force == 0 ]] && docker image inspect "$BASE_IMAGE" >/dev/null 2>&1; then
  log "$BASE_IMAGE exists; nothing to do"
  exit 0
fi

if [[ $force == 1 || ! -s $TARBALL ]]; then
  if ! command -v debootstrap >/dev/null; then
    log "installing debootstrap"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq debootstrap >/dev/null
  fi
  mkdir -p "$CACHE_DIR"
  rootfs=$(mktemp -d "$CACHE_DIR/rootfs.XXXXXX")
  trap 'rm -rf "$rootfs"' EXIT
  log "debootstrap --variant=minbase $DEBIAN_SUITE (+$PACKAGES) from $DEBIAN_MIRROR"
  debootstrap --variant=minbase --include="$PACKAGES" "$DEBIAN_SUITE" "$rootfs" "$DEBIAN_MIRROR" \
    >"$CACHE_DIR/debootstrap.log" 2>&1 || { tail -20 "$CACHE_DIR/debootstrap.log" >&2; exit 1; }
  # Trim what a runtime image never reads: package caches and lists, docs, man pages, locales.
  rm -rf "$rootfs"/var/cache/apt/* "$rootfs"/var/lib/apt/lists/* "$rootfs"/var/log/* \
    "$rootfs"/usr/share/doc/* "$rootfs"/usr/share/man/* "$rootfs"/usr/share/info/* \
    "$rootfs"/usr/share/locale/* "$rootfs"/usr/share/lintian "$rootfs"/tmp/* \
    "$rootfs"/var/cache/debconf/*-old "$rootfs"/var/lib/dpkg/*-old
  # The image gets its resolver and hosts files from the engine; keep no build-host leftovers.
  : >"$rootfs/etc/resolv.conf"
  echo lunar-grasp >"$rootfs/etc/hostname"
  tar --numeric-owner -C "$rootfs" -cf "$TARBALL.tmp" .
  mv "$TARBALL.tmp" "$TARBALL"
  log "rootfs cached at ${TARBALL#"$ROOT"/} ($(du -h "$TARBALL" | cut -f1))"
fi

docker import \
  --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
  --change 'ENV LANG=C.UTF-8' \
  --change 'CMD ["/bin/bash"]' \
  --message "debootstrap --variant=minbase $DEBIAN_SUITE +$PACKAGES" \
  "$TARBALL" "$BASE_IMAGE" >/dev/null
log "tagged $BASE_IMAGE ($(docker image inspect -f '{{.Size}}' "$BASE_IMAGE" | numfmt --to=iec)) in $((SECONDS - start)) s"
