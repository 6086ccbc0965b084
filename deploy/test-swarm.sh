#!/usr/bin/env bash
# Docker Swarm test of deploy/stack.yaml (run by .ci/run after deploy/test-compose.sh, whose
# images it reuses; SKIP_BUILD=0 builds them first). On a one-node swarm of this machine:
#   1. docker swarm init (unless the engine is already in a swarm), docker stack deploy,
#      3 actor replicas, a token per role (Swarm secrets): env and gradient steps advance and
#      `lunar-grasp status` (the operator's token) reports 3 actors; the actors' token is refused
#   2. docker service scale actor=5: 5 report
#   3. one actor container killed (SIGKILL): Swarm starts a new task in its slot, 5 report again
#   4. replay restarted (docker service update --force): the new task restores every transition
#      the old one held at its final checkpoint, actors and learner reconnect, training goes on
# Then docker stack rm and, when this script made the swarm, docker swarm leave --force,
# whatever happened.
set -euo pipefail

ROOT=$(cd "$(dirname "$0")/.." && pwd)
cd "$ROOT/deploy"
export IMAGE_PREFIX=${IMAGE_PREFIX:-lunar-grasp}
STACK=${STACK:-lgswarm$$}
STACK_TIMEOUT=${STACK_TIMEOUT:-240}
TEST_DIR=$(mktemp -d)
# The quick preset with frequent learner checkpoints and no end of training within the test.
sed -e 's/^checkpoint_every = .*/checkpoint_every = 100/' -e 's/^total_timesteps = .*/total_timesteps = 1000000/' \
  "$ROOT/configs/quick.toml" >"$TEST_DIR/run.toml"
export LG_CONFIG=$TEST_DIR/run.toml
for role in actor learner operator; do
  printf 'lgswarm-%s-token-%s' "$role" "$(date +%s%N)" >"$TEST_DIR/$role.token"
done
export LG_ACTOR_TOKEN_FILE=$TEST_DIR/actor.token LG_LEARNER_TOKEN_FILE=$TEST_DIR/learner.token
export LG_OPERATOR_TOKEN_FILE=$TEST_DIR/operator.token
export LG_ACTORS=3

log() { echo "[test-swarm $(date +%T)] $*" >&2; }
fail() { log "FAIL: $*"; exit 1; }
t_phase=$SECONDS
phase_done() { log "$1: done in $((SECONDS - t_phase)) s"; t_phase=$SECONDS; }

made_swarm=0
teardown() {
  local rc=$?
  if [[ $rc != 0 ]]; then
    log "state of the failed run:"
    docker stack ps --no-trunc "$STACK" >&2 2>/dev/null || true
    for s in replay learner actor; do
      log "--- $s"
      docker service logs --no-task-ids --tail 30 "${STACK}_$s" >&2 2>/dev/null || true
    done
  fi
  docker stack rm "$STACK" >/dev/null 2>&1 || true
  # Wait for the stack's containers and network to go, so its volumes can be removed.
  for _ in $(seq 60); do
    [[ -z $(docker ps -aq -f "label=com.docker.stack.namespace=$STACK") ]] && break
    sleep 1
  done
  docker ps -aq -f "label=com.docker.stack.namespace=$STACK" | xargs -r docker rm -f >/dev/null 2>&1 || true
  docker volume ls -q -f "label=com.docker.stack.namespace=$STACK" | xargs -r docker volume rm >/dev/null 2>&1 || true
  if [[ $made_swarm == 1 ]]; then docker swarm leave --force >/dev/null 2>&1 || true; fi
  rm -rf "$TEST_DIR"
  exit "$rc"
}
trap teardown EXIT
trap 'exit 130' INT TERM

if [[ ${SKIP_BUILD:-1} != 1 ]]; then bash build-images.sh; fi
for s in replay learner actor; do
  docker image inspect "$IMAGE_PREFIX/$s:latest" >/dev/null 2>&1 || fail "no image $IMAGE_PREFIX/$s:latest (bash deploy/build-images.sh)"
done

if [[ $(docker info -f '{{.Swarm.LocalNodeState}}') != active ]]; then
  docker swarm init --advertise-addr 127.0.0.1 >/dev/null
  made_swarm=1
  log "swarm initialised on this node"
fi

# The running container of one task of service $1 (the newest).
container_of() {
  docker ps -q -f "label=com.docker.swarm.service.name=${STACK}_$1" -f status=running | sed -n 1p
}

# Prints "env_steps gradient_steps live_actors" from `lunar-grasp status` inside replay's task.
status_numbers() {
  local id json
  id=$(container_of replay)
  [[ -n $id ]] || return 1
  json=$(docker exec "$id" lunar-grasp status --endpoint=http://127.0.0.1:50051 --json) || return 1
  python3 -c '
import json, sys
s = json.loads(sys.argv[1])
print(int(s["global_env_steps"]), int(s["gradient_steps"]), int(s["live_actors"]))' "$json"
}

# shellcheck source=deploy/test-lib.sh
source "$ROOT/deploy/test-lib.sh" # wait_progress

# Waits until service $1 runs $2 tasks.
wait_replicas() {
  local deadline=$((SECONDS + STACK_TIMEOUT)) n
  while :; do
    n=$(docker service ps -q -f desired-state=running "${STACK}_$1" | xargs -r docker inspect -f '{{.Status.State}}' | grep -c '^running$' || true)
    ((n == $2)) && return 0
    ((SECONDS < deadline)) || fail "${STACK}_$1: $n of $2 tasks running after $STACK_TIMEOUT s"
    sleep 1
  done
}

docker stack deploy --resolve-image never -c stack.yaml "$STACK" >/dev/null
wait_replicas replay 1
wait_replicas learner 1
wait_replicas actor 3
read -r env grad < <(wait_progress 3 0 0) || exit 1
log "stack deployed: 3 actors report; env steps $env, gradient steps $grad"
read -r env grad < <(wait_progress 3 "$env" "$grad") || exit 1
log "training advances: env steps $env, gradient steps $grad"
denied=$(docker exec "$(container_of replay)" lunar-grasp status --endpoint=http://127.0.0.1:50051 --json \
  --token-file=/run/secrets/lg_actor_token 2>&1) && fail "the actors' token read the status: $denied"
grep -q "PermissionDenied\|may not call" <<<"$denied" || fail "the actors' token's status call: $denied"
log "the actors' token is refused the operators' status call (PERMISSION_DENIED)"
phase_done deploy

docker service scale -d "${STACK}_actor=5" >/dev/null
wait_replicas actor 5
read -r env grad < <(wait_progress 5 "$env" "$grad") || exit 1
log "scaled to 5: 5 actors report; env steps $env, gradient steps $grad"
phase_done scale

victim=$(container_of actor)
docker kill -s KILL "$victim" >/dev/null
docker wait "$victim" >/dev/null 2>&1 || true
deadline=$((SECONDS + STACK_TIMEOUT))
while :; do
  ids=$(docker ps -q -f "label=com.docker.swarm.service.name=${STACK}_actor" -f status=running)
  (($(grep -c . <<<"$ids") == 5)) && ! grep -q "^$victim" <<<"$ids" && break
  ((SECONDS < deadline)) || fail "Swarm did not replace the killed actor within $STACK_TIMEOUT s"
  sleep 1
done
wait_replicas actor 5
read -r env grad < <(wait_progress 5 "$env" "$grad") || exit 1
log "actor ${victim:0:12} killed: Swarm rescheduled it, 5 actors report; env steps $env, gradient steps $grad"
phase_done reschedule

old=$(container_of replay)
docker service update -d --force "${STACK}_replay" >/dev/null
deadline=$((SECONDS + STACK_TIMEOUT))
# One look per try: between two looks the old task may be gone and the new one not yet up.
until new=$(container_of replay) && [[ -n $new && $new != "$old" ]]; do
  ((SECONDS < deadline)) || fail "replay was not restarted within $STACK_TIMEOUT s"
  sleep 1
done
saved=$(docker logs "$old" 2>&1 | sed -n 's/.*final checkpoint: \([0-9]*\) items.*/\1/p' | tail -1)
[[ -n $saved && $saved -gt 0 ]] || fail "the stopped replay task wrote no final checkpoint"
deadline=$((SECONDS + STACK_TIMEOUT))
until restored=$(docker logs "$new" 2>&1 | sed -n 's/.*restored \([0-9]*\) transitions.*/\1/p' | tail -1) && [[ -n $restored ]]; do
  ((SECONDS < deadline)) || fail "the new replay task restored nothing"
  sleep 1
done
((restored == saved)) || fail "replay restart: $saved transitions checkpointed, $restored restored"
read -r env grad < <(wait_progress 5 "$env" "$grad") || exit 1
log "replay restarted: $restored of $saved checkpointed transitions restored; actors and learner reconnected (env $env, grad $grad)"
phase_done "replay restart"
echo "swarm: stack deployed, scaled 3 -> 5, a killed actor rescheduled, replay restarted with nothing lost"
