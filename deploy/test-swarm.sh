#!/usr/bin/env bash
# Docker Swarm test of deploy/stack.yaml across three Docker engines (run by .ci/run after
# deploy/test-compose.sh, whose images it reuses; SKIP_BUILD=0 builds them first). Each engine
# runs in a container of this machine's engine (deploy/swarm-node: docker-in-docker on the local
# base image, nothing pulled) on a private bridge network: one manager and two workers, the
# project's images loaded into each (docker save | docker load).
#   1. docker stack deploy on the manager: replay and learner placed on the manager, 4 actors
#      spread over the workers (LG_*_CONSTRAINT); every actor on both workers inserts over gRPC
#      across the overlay network; each role's Swarm secret reaches only that role's tasks on
#      the other nodes, and the actors' token is refused the operators' status call
#   2. one worker's engine container killed: Swarm reschedules its actors onto the other worker,
#      they rejoin, the learner keeps stepping, and every transition replay had acknowledged
#      before the loss is still there
#   3. replay restarted (docker service update --force): the new task restores every transition
#      the old one held at its final checkpoint, actors and learner reconnect, training goes on
# The nodes, their volumes and the network are removed on every exit.
set -euo pipefail

ROOT=$(cd "$(dirname "$0")/.." && pwd)
cd "$ROOT/deploy"
export IMAGE_PREFIX=${IMAGE_PREFIX:-lunar-grasp}
BASE_IMAGE=${BASE_IMAGE:-$IMAGE_PREFIX/base:bookworm}
NODE_IMAGE=$IMAGE_PREFIX/swarm-node:latest
ID=lgswarm$$
NET=$ID-net
MANAGER=$ID-manager
WORKERS=("$ID-worker1" "$ID-worker2")
STACK=lg
ACTORS=4
STACK_TIMEOUT=${STACK_TIMEOUT:-240}
TEST_DIR=$(mktemp -d)
export DOCKER_BUILDKIT=0

log() { echo "[test-swarm $(date +%T)] $*" >&2; }
fail() { log "FAIL: $*"; exit 1; }
t_phase=$SECONDS
phase_done() { log "$1: done in $((SECONDS - t_phase)) s"; t_phase=$SECONDS; }
# on NODE CMD...: CMD on NODE's engine.
on() { local node=$1; shift; docker exec "$node" "$@"; }

teardown() {
  local rc=$?
  if [[ $rc != 0 ]] && docker inspect "$MANAGER" >/dev/null 2>&1; then
    log "state of the failed run:"
    on "$MANAGER" docker node ls >&2 2>/dev/null || true
    on "$MANAGER" docker stack ps --no-trunc "$STACK" >&2 2>/dev/null || true
    for s in replay learner actor; do
      log "--- $s"
      on "$MANAGER" docker service logs --no-task-ids --tail 30 "${STACK}_$s" >&2 2>/dev/null || true
    done
  fi
  docker rm -fv "$MANAGER" "${WORKERS[@]}" >/dev/null 2>&1 || true
  docker network rm "$NET" >/dev/null 2>&1 || true
  rm -rf "$TEST_DIR"
  exit "$rc"
}
trap teardown EXIT
trap 'exit 130' INT TERM

if [[ ${SKIP_BUILD:-1} != 1 ]]; then bash build-images.sh; fi
for s in replay learner actor; do
  docker image inspect "$IMAGE_PREFIX/$s:latest" >/dev/null 2>&1 || fail "no image $IMAGE_PREFIX/$s:latest (bash deploy/build-images.sh)"
done
docker build -q --build-arg BASE_IMAGE="$BASE_IMAGE" -t "$NODE_IMAGE" swarm-node >/dev/null
phase_done "node image"

# --- three engines -----------------------------------------------------------------------------
# What dockerd needs in a container: every capability but CAP_SYS_RESOURCE (which this machine's
# engine does not hold, so --privileged fails here), no seccomp/AppArmor filter, /dev/fuse for
# fuse-overlayfs, the cgroup tree, and its own /var/lib/docker (an anonymous volume).
storage="fuse-overlayfs"
fuse=(--device /dev/fuse)
[[ -c /dev/fuse ]] || { storage=vfs; fuse=(); }
docker network create "$NET" >/dev/null
for node in "$MANAGER" "${WORKERS[@]}"; do
  docker run -d --name "$node" --hostname "$node" --network "$NET" \
    --cap-add ALL --cap-drop SYS_RESOURCE --security-opt seccomp=unconfined \
    --security-opt apparmor=unconfined "${fuse[@]}" -v /sys/fs/cgroup:/sys/fs/cgroup \
    --tmpfs /run --mount type=volume,dst=/var/lib/docker \
    "$NODE_IMAGE" --storage-driver "$storage" >/dev/null
done
for node in "$MANAGER" "${WORKERS[@]}"; do
  deadline=$((SECONDS + 60))
  until on "$node" docker info >/dev/null 2>&1; do
    ((SECONDS < deadline)) || fail "the engine in $node did not start: $(docker logs --tail 5 "$node" 2>&1)"
    sleep 1
  done
done
manager_ip=$(docker inspect -f "{{(index .NetworkSettings.Networks \"$NET\").IPAddress}}" "$MANAGER")
on "$MANAGER" docker swarm init --advertise-addr "$manager_ip" >/dev/null
join=$(on "$MANAGER" docker swarm join-token -q worker)
for node in "${WORKERS[@]}"; do
  on "$node" docker swarm join --token "$join" "$manager_ip:2377" >/dev/null
done
(($(on "$MANAGER" docker node ls -q | wc -l) == 3)) || fail "the swarm has not 3 nodes"
# Each node gets the images its tasks run: replay and learner the manager, actor the workers.
docker save "$IMAGE_PREFIX/replay:latest" "$IMAGE_PREFIX/learner:latest" | docker exec -i "$MANAGER" docker load >/dev/null
for node in "${WORKERS[@]}"; do
  docker save "$IMAGE_PREFIX/actor:latest" | docker exec -i "$node" docker load >/dev/null
done
log "swarm of 3 engines ($storage storage): manager $manager_ip, workers ${WORKERS[*]}; images loaded"
phase_done "swarm"

# --- the stack -------------------------------------------------------------------------------
# The quick preset with frequent learner checkpoints, a table that holds every transition of the
# test and no end of training within it.
sed -e 's/^checkpoint_every = .*/checkpoint_every = 100/' -e 's/^total_timesteps = .*/total_timesteps = 1000000/' \
  -e 's/^buffer_size = .*/buffer_size = 1000000/' "$ROOT/configs/quick.toml" >"$TEST_DIR/run.toml"
for role in actor learner operator; do
  printf 'lgswarm-%s-token-%s' "$role" "$(date +%s%N)" >"$TEST_DIR/$role.token"
done
cp stack.yaml "$TEST_DIR/stack.yaml"
docker cp "$TEST_DIR" "$MANAGER:/deploy" >/dev/null
on "$MANAGER" env LG_CONFIG=/deploy/run.toml LG_ACTORS=$ACTORS \
  LG_ACTOR_TOKEN_FILE=/deploy/actor.token LG_LEARNER_TOKEN_FILE=/deploy/learner.token \
  LG_OPERATOR_TOKEN_FILE=/deploy/operator.token \
  LG_REPLAY_CONSTRAINT='node.role == manager' LG_LEARNER_CONSTRAINT='node.role == manager' \
  LG_ACTOR_CONSTRAINT='node.role == worker' \
  docker stack deploy --resolve-image never -c /deploy/stack.yaml "$STACK" >/dev/null

# The running container of one task of service $1 on the manager (replay, learner).
container_of() {
  on "$MANAGER" docker ps -q -f "label=com.docker.swarm.service.name=${STACK}_$1" -f status=running | sed -n 1p
}

# The status JSON from `lunar-grasp status` inside replay's task (the operator's token).
status_json() {
  local id
  id=$(container_of replay)
  [[ -n $id ]] || return 1
  on "$MANAGER" docker exec "$id" lunar-grasp status --endpoint=http://127.0.0.1:50051 --json
}

# Prints "env_steps gradient_steps live_actors" (for wait_progress).
status_numbers() {
  local json
  json=$(status_json) || return 1
  python3 -c '
import json, sys
s = json.loads(sys.argv[1])
print(int(s["global_env_steps"]), int(s["gradient_steps"]), int(s["live_actors"]))' "$json"
}

# shellcheck source=deploy/test-lib.sh
source "$ROOT/deploy/test-lib.sh" # wait_progress

# "slot node" for each running actor task.
actor_placement() {
  on "$MANAGER" docker service ps -f desired-state=running --format '{{.Name}} {{.Node}} {{.CurrentState}}' "${STACK}_actor" |
    awk '$3 == "Running" { sub(/.*\./, "", $1); print $1, $2 }'
}

# Waits until service $1 runs $2 tasks.
wait_replicas() {
  local deadline=$((SECONDS + STACK_TIMEOUT)) n
  while :; do
    n=$(on "$MANAGER" docker service ps -f desired-state=running --format '{{.CurrentState}}' "${STACK}_$1" | grep -c '^Running' || true)
    ((n == $2)) && return 0
    ((SECONDS < deadline)) || fail "${STACK}_$1: $n of $2 tasks running after $STACK_TIMEOUT s"
    sleep 1
  done
}

# Waits until every actor slot in $1 (space-separated) has inserted more than it had in the
# status JSON $2; prints the new status JSON.
wait_actors_insert() {
  local slots=$1 before=$2 deadline=$((SECONDS + STACK_TIMEOUT)) now
  while :; do
    if now=$(status_json 2>/dev/null) && python3 -c '
import json, sys
slots = [int(s) for s in sys.argv[1].split()]
steps = lambda s: {a["actor_id"]: int(a["steps"]) for a in json.loads(s)["actors"]}
before, now = steps(sys.argv[2]), steps(sys.argv[3])
sys.exit(0 if all(now.get(i, 0) > before.get(i, 0) for i in slots) else 1)' "$slots" "$before" "$now"; then
      echo "$now"
      return 0
    fi
    ((SECONDS < deadline)) || fail "within $STACK_TIMEOUT s: actors $slots did not all insert (last status: ${now:-none})"
    sleep 2
  done
}

# The value of a dotted field of a status JSON, e.g. `field "$json" replay.size`.
field() {
  python3 -c '
import json, sys
v = json.loads(sys.argv[1])
for k in sys.argv[2].split("."): v = v[k]
print(v)' "$1" "$2"
}

wait_replicas replay 1
wait_replicas learner 1
wait_replicas actor $ACTORS
for s in replay learner; do
  node=$(on "$MANAGER" docker service ps -f desired-state=running --format '{{.Node}}' "${STACK}_$s")
  [[ $node == "$MANAGER" ]] || fail "$s runs on $node, not on the manager"
done
placement=$(actor_placement)
for node in "${WORKERS[@]}"; do
  grep -q " $node\$" <<<"$placement" || fail "no actor on $node: $placement"
done
read -r env grad < <(wait_progress $ACTORS 0 0) || exit 1
empty='{"actors": []}'
st=$(wait_actors_insert "$(cut -d' ' -f1 <<<"$placement" | tr '\n' ' ')" "$empty")
log "stack deployed: replay and learner on the manager, actors (slot node) $(tr '\n' ',' <<<"$placement"); every actor inserts across the overlay network; env $env, grad $grad"

# Secrets: each task holds its own role's token only, on whichever node it runs.
secrets_in() { # secrets_in NODE SERVICE: the secret files in that service's task on NODE
  local id
  id=$(on "$1" docker ps -q -f "label=com.docker.swarm.service.name=${STACK}_$2" -f status=running | sed -n 1p)
  [[ -n $id ]] || fail "no $2 task on $1"
  on "$1" docker exec "$id" ls /run/secrets | tr '\n' ' '
}
for node in "${WORKERS[@]}"; do
  got=$(secrets_in "$node" actor)
  [[ $got == "lg_actor_token " ]] || fail "an actor task on $node holds the secrets: $got"
done
got=$(secrets_in "$MANAGER" learner)
[[ $got == "lg_learner_token " ]] || fail "the learner task holds the secrets: $got"
got=$(secrets_in "$MANAGER" replay)
[[ $got == "lg_actor_token lg_learner_token lg_operator_token " ]] || fail "the replay task holds the secrets: $got"
denied=$(on "$MANAGER" docker exec "$(container_of replay)" lunar-grasp status --endpoint=http://127.0.0.1:50051 --json \
  --token-file=/run/secrets/lg_actor_token 2>&1) && fail "the actors' token read the status: $denied"
grep -q "PermissionDenied\|may not call" <<<"$denied" || fail "the actors' token's status call: $denied"
log "secrets: actor tasks on both workers hold lg_actor_token only, the learner lg_learner_token only; the actors' token is refused the status call"
phase_done deploy

# --- a worker lost ---------------------------------------------------------------------------
lost=${WORKERS[1]} kept=${WORKERS[0]}
st=$(status_json)
acked=$(field "$st" replay.size)
inserts=$(field "$st" rate_limiter.inserts)
docker kill "$lost" >/dev/null
t_kill=$SECONDS
log "$lost's engine killed with $(grep -c " $lost\$" <<<"$placement") actors; replay held $acked acknowledged transitions"
deadline=$((SECONDS + STACK_TIMEOUT))
until [[ $(on "$MANAGER" docker node inspect -f '{{.Status.State}}' "$lost" 2>/dev/null) == down ]]; do
  ((SECONDS < deadline)) || fail "the manager did not mark $lost down within $STACK_TIMEOUT s"
  sleep 1
done
t_down=$((SECONDS - t_kill))
deadline=$((SECONDS + STACK_TIMEOUT))
while :; do
  placement=$(actor_placement)
  (($(grep -c " $kept\$" <<<"$placement") == ACTORS)) && break
  ((SECONDS < deadline)) || fail "the actors were not all rescheduled onto $kept: $placement"
  sleep 1
done
log "$lost marked down after $t_down s; all $ACTORS actors running on $kept after $((SECONDS - t_kill)) s"
st=$(wait_actors_insert "$(cut -d' ' -f1 <<<"$placement" | tr '\n' ' ')" "$st")
read -r env2 grad2 < <(wait_progress $ACTORS "$(field "$st" global_env_steps)" "$grad") || exit 1
st=$(status_json)
((grad2 > grad)) || fail "the learner stopped stepping"
(($(field "$st" replay.size) >= acked)) || fail "replay holds $(field "$st" replay.size) transitions, fewer than the $acked acknowledged before the loss"
(($(field "$st" rate_limiter.inserts) >= inserts)) || fail "replay's insert count went back"
log "node lost: its actors rescheduled onto $kept and inserting again, $ACTORS live; replay holds $(field "$st" replay.size) >= $acked acknowledged before; learner $grad -> $grad2 gradient steps"
phase_done "node loss"

# --- replay restarted --------------------------------------------------------------------------
old=$(container_of replay)
on "$MANAGER" docker service update -d --force "${STACK}_replay" >/dev/null
deadline=$((SECONDS + STACK_TIMEOUT))
# One look per try: between two looks the old task may be gone and the new one not yet up.
until new=$(container_of replay) && [[ -n $new && $new != "$old" ]]; do
  ((SECONDS < deadline)) || fail "replay was not restarted within $STACK_TIMEOUT s"
  sleep 1
done
saved=$(on "$MANAGER" docker logs "$old" 2>&1 | sed -n 's/.*final checkpoint: \([0-9]*\) items.*/\1/p' | tail -1)
[[ -n $saved && $saved -gt 0 ]] || fail "the stopped replay task wrote no final checkpoint"
deadline=$((SECONDS + STACK_TIMEOUT))
until restored=$(on "$MANAGER" docker logs "$new" 2>&1 | sed -n 's/.*restored \([0-9]*\) transitions.*/\1/p' | tail -1) && [[ -n $restored ]]; do
  ((SECONDS < deadline)) || fail "the new replay task restored nothing"
  sleep 1
done
((restored == saved)) || fail "replay restart: $saved transitions checkpointed, $restored restored"
read -r env grad < <(wait_progress $ACTORS "$env2" "$grad2") || exit 1
log "replay restarted: $restored of $saved checkpointed transitions restored; actors and learner reconnected (env $env, grad $grad)"
phase_done "replay restart"
echo "swarm: 3 engines; stack deployed with actors on both workers; a worker lost, its actors rescheduled with nothing acknowledged lost; replay restarted with nothing lost"
