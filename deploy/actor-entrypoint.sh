#!/bin/bash
# The actor image's entrypoint (installed as /usr/local/bin/lg-actor): runs `actor run` with a
# small unique --actor-id when none is given (iceoryx2 indexes its per-actor ports by it, up to
# the replay's max_actors). The id comes from, in order:
#   LG_ACTOR_ID when numeric; the ordinal of a pod name like `actor-3` (Kubernetes StatefulSet);
#   else a lease taken atomically (mkdir) in a directory all actors of the host share (the
#   iceoryx2 volume in compose), kept across restarts of the same container (same hostname).
set -euo pipefail
BIN=${LG_ACTOR_BIN:-/usr/local/bin/actor}
LEASES=${LG_ACTOR_LEASES:-/tmp/iceoryx2/actor-ids}
MAX=${LG_MAX_ACTORS:-64}

lease() {
  local f i
  mkdir -p "$LEASES"
  for f in "$LEASES"/*/host; do
    [[ -f $f && $(<"$f") == "$HOSTNAME" ]] && { basename "$(dirname "$f")"; return; }
  done
  for ((i = 0; i < MAX; i++)); do
    if mkdir "$LEASES/$i" 2>/dev/null; then
      echo "$HOSTNAME" >"$LEASES/$i/host"
      echo "$i"
      return
    fi
  done
  echo "lg-actor: all $MAX actor ids in $LEASES are taken" >&2
  return 1
}

if [[ ${1:-} == run && " $* " != *" --actor-id"* ]]; then
  if [[ ${LG_ACTOR_ID:-} =~ ^[0-9]+$ ]]; then
    id=$LG_ACTOR_ID
  elif [[ ${LG_ACTOR_ID:-} =~ -([0-9]+)$ ]]; then
    id=${BASH_REMATCH[1]}
  else
    id=$(lease)
  fi
  shift
  set -- run --actor-id="$id" "$@"
fi
exec "$BIN" "$@"
