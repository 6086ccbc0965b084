#!/usr/bin/env bash
# Docker test of the deployment (run by .ci/run). Phases, each timed:
#   1. images    build them (deploy/build-images.sh; SKIP_BUILD=1 reuses existing ones), then run
#                every image's `--help` in a container without network
#   2. plumbing  the compose wiring with `sleep` in place of the binaries (deploy/test/plumbing.yaml):
#                3 actors, shared /dev/shm and iceoryx2 volume, service DNS, scale to 5, kill -9 and
#                restart an actor, network cut-off and reconnect, tear down
#   3. actors    replay + 3 real actors (no learner), gRPC then iceoryx2: every actor finishes episodes
#   4. stack     the real stack: 3 actors, over gRPC env steps and gradient steps advance and 3 actors
#                report; scale to 5 and 5 report; tear down. Runs when the binaries offer every
#                subcommand and flag compose.yaml uses (checked from their --help); otherwise it is
#                reported SKIPPED, or fails with LG_REQUIRE_STACK=1.
#   5. faults    (LG_FAULT_TESTS=1) issue 6's container faults on the running stack
# A skipped phase fails the test unless LG_ALLOW_SKIP names it (comma-separated, e.g.
# LG_ALLOW_SKIP=stack,faults); the end lists the phases run and skipped.
# Everything is torn down on exit (trap), whatever happened.
set -euo pipefail

ROOT=$(cd "$(dirname "$0")/.." && pwd)
cd "$ROOT/deploy"
export IMAGE_PREFIX=${IMAGE_PREFIX:-lunar-grasp}
export COMPOSE_PROJECT_NAME=${COMPOSE_PROJECT_NAME:-lgtest$$}
export LG_REPLAY_PORT='' # an ephemeral loopback port: never collides with a local run
export LG_RESTART=no                    # a crash must fail the test, not loop
export LG_TRANSPORT=${LG_TEST_TRANSPORT:-grpc} # the stack phase in either mode
# A token per role (replay refuses 0.0.0.0 without any): least privilege, as deploy/README.md
# recommends; the stack phase checks that the actors' token cannot read the status.
stamp=$(date +%s%N)
export LG_ACTOR_TOKEN=lgtest-actor-$stamp LG_LEARNER_TOKEN=lgtest-learner-$stamp LG_OPERATOR_TOKEN=lgtest-operator-$stamp
unset LG_TOKEN
LG_SHM_SECRET=$(head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \n')
export LG_SHM_SECRET
STACK_TIMEOUT=${STACK_TIMEOUT:-240}      # seconds for the stack to become healthy / make progress
# The quick preset with frequent learner checkpoints (the fault phase resumes from one) and no
# end of training within the test.
TEST_DIR=$(mktemp -d)
sed -e 's/^checkpoint_every = .*/checkpoint_every = 100/' -e 's/^total_timesteps = .*/total_timesteps = 1000000/' \
  "$ROOT/configs/quick.toml" >"$TEST_DIR/run.toml"
export LG_CONFIG=${LG_CONFIG:-$TEST_DIR/run.toml}
# Without a learner, replay's rate limiter holds inserts back once learning_starts (plus one
# round of samples) are stored: two quick actors fill the quick preset's 20k in about 30 s, and
# a third that started later (a slow container start) would then wait before its first episode
# ends. The actors phase therefore runs with a buffer (and learning_starts) of a million, more
# than 3 actors insert within the phase's time, so the limiter never holds anyone back there.
ACTORS_CONFIG=$TEST_DIR/actors.toml
sed -e "s/^learning_starts = .*/learning_starts = 1000000/" -e "s/^buffer_size = .*/buffer_size = 1000000/" \
  "$LG_CONFIG" >"$ACTORS_CONFIG"
SERVICES=(replay learner actor)
PY=python3
/usr/bin/python3 -c 'import yaml' 2>/dev/null && PY=/usr/bin/python3 # docker-compose's own python

log() { echo "[test-compose $(date +%T)] $*" >&2; }
# The reason is kept in a file (fail may run in a subshell) and repeated after the logs on exit.
fail() { log "FAIL: $*"; echo "$*" >>"$TEST_DIR/failure"; exit 1; }
t_phase=$SECONDS
ran=() skipped=()
phase_done() { log "phase $1: done in $((SECONDS - t_phase)) s"; t_phase=$SECONDS; ran+=("$1"); }
phase_skipped() { log "phase $1: SKIPPED ($2)"; t_phase=$SECONDS; skipped+=("$1"); }

compose_files=(-f compose.yaml)
dc() { docker-compose "${compose_files[@]}" "$@"; }
teardown() {
  local rc=$?
  if [[ $rc != 0 ]]; then
    log "logs of the failed run:"
    dc logs --no-color --tail=40 >&2 2>/dev/null || true
    [[ -s $TEST_DIR/failure ]] && log "FAIL (repeated after the logs): $(cat "$TEST_DIR/failure")"
  fi
  dc down -v --remove-orphans --timeout 10 >/dev/null 2>&1 || true
  rm -rf "$TEST_DIR"
  exit "$rc"
}
trap teardown EXIT
trap 'exit 130' INT TERM

# Waits until every container of the project is running and healthy; fails fast on one that exited.
wait_healthy() {
  local deadline=$((SECONDS + $1)) ids state
  while :; do
    ids=$(dc ps -q)
    [[ -n $ids ]] || fail "no containers"
    # shellcheck disable=SC2086
    state=$(docker inspect -f '{{.Name}} {{.State.Status}} {{if .State.Health}}{{.State.Health.Status}}{{else}}none{{end}}' $ids)
    if grep -qE ' (exited|dead) ' <<<"$state"; then fail "container exited:"$'\n'"$state"; fi
    if ! grep -qvE ' running healthy$' <<<"$state"; then return 0; fi
    ((SECONDS < deadline)) || fail "not healthy within $1 s:"$'\n'"$state"
    sleep 1
  done
}
NETWORK=${COMPOSE_PROJECT_NAME}_training
kill_actor() { # kill -9 one actor; prints its container id
  local id
  id=$(dc ps -q actor | sed -n 1p)
  docker kill -s KILL "$id" >/dev/null
  docker wait "$id" >/dev/null || true
  echo "$id"
}
count_running() { dc ps -q "$1" | xargs -r docker inspect -f '{{.State.Running}}' | grep -c true || true; }

# ---------------------------------------------------------------------------------------------
phase_images() {
  if [[ ${SKIP_BUILD:-0} != 1 ]]; then bash build-images.sh; fi
  local s out
  for s in "${SERVICES[@]}"; do
    out=$(docker run --rm --network none "$IMAGE_PREFIX/$s:latest" --help 2>&1) ||
      fail "$s --help exited non-zero: $out"
    if grep -q Usage <<<"$out"; then
      log "$s --help: ok ($(wc -l <<<"$out") lines)"
    else
      [[ ${LG_REQUIRE_STACK:-0} == 1 ]] && fail "$s --help prints no usage"
      log "$s --help: exit 0 but no usage text (placeholder binary?)"
    fi
  done
  # libtorch really loads and computes inside the images (a few gradient steps / env steps).
  local help
  help=$(docker run --rm --network none "$IMAGE_PREFIX/learner:latest" --help)
  if grep -q '^  bench' <<<"$help"; then
    out=$(docker run --rm --network none "$IMAGE_PREFIX/learner:latest" --threads 1 bench --steps 5 --json) ||
      fail "learner bench failed in its image: $out"
    log "learner bench in its image: $out"
  fi
  help=$(docker run --rm --network none "$IMAGE_PREFIX/actor:latest" --help)
  if grep -q '^  bench' <<<"$help"; then
    out=$(docker run --rm --network none "$IMAGE_PREFIX/actor:latest" bench --steps 10 --json) ||
      fail "actor bench failed in its image: $out"
    log "actor bench in its image: ok"
  fi
  phase_done images
}

phase_plumbing() {
  compose_files=(-f compose.yaml -f test/plumbing.yaml)
  dc up -d --scale actor=3 2>&1 | grep -v -E '^(Creating|Starting) ' >&2 || true
  wait_healthy 60
  [[ $(count_running actor) == 3 ]] || fail "expected 3 actors running, got $(count_running actor)"
  local replay_id token id
  replay_id=$(dc ps -q replay)
  token=probe-$RANDOM$RANDOM
  docker exec "$replay_id" bash -c "echo $token >/dev/shm/lg-probe && echo $token >/tmp/iceoryx2/lg-probe"
  [[ $(docker exec "$replay_id" df -k --output=size /dev/shm | tail -1) -gt 1000000 ]] ||
    fail "replay's /dev/shm is smaller than 1 GB (shm_size not applied)"
  for id in $(dc ps -q actor) $(dc ps -q learner); do
    [[ $(docker exec "$id" cat /dev/shm/lg-probe) == "$token" ]] || fail "$id does not share replay's /dev/shm"
    [[ $(docker exec "$id" cat /tmp/iceoryx2/lg-probe) == "$token" ]] || fail "$id does not share the iceoryx2 volume"
    docker exec "$id" getent hosts replay >/dev/null || fail "$id cannot resolve 'replay'"
  done
  log "3 actors + learner share replay's /dev/shm and /tmp/iceoryx2 and resolve replay"
  dc up -d --no-recreate --scale actor=5 2>&1 | grep -v -E '^(Creating|Starting) ' >&2 || true
  wait_healthy 60
  [[ $(count_running actor) == 5 ]] || fail "expected 5 actors after scaling, got $(count_running actor)"
  [[ $(dc ps -q replay) == "$replay_id" ]] || fail "scaling recreated the replay container"
  log "scaled to 5 actors without recreating replay"
  local first_id first again sorted
  lg_actor_id() { docker exec -e LG_ACTOR_BIN=echo "$1" lg-actor run | sed -n 's/^run --actor-id=//p'; }
  first_id=$(dc ps -q actor | sed -n 1p)
  first=$(lg_actor_id "$first_id")
  sorted=$(for id in $(dc ps -q actor | tail -n +2); do lg_actor_id "$id"; done | { cat; echo "$first"; } |
    sort -n | tr '\n' ' ')
  [[ $sorted == "0 1 2 3 4 " ]] || fail "actor ids from lg-actor are not 0..4: '$sorted'"
  again=$(lg_actor_id "$first_id")
  [[ $again == "$first" ]] || fail "lg-actor gave container $first_id id $again after $first"
  log "lg-actor gives the 5 actors the ids 0..4, stable per container"
  # The fault tools the fault phase uses: kill -9 and restart an actor, cut one off the network.
  id=$(kill_actor)
  [[ $(count_running actor) == 4 ]] || fail "kill -9 of $id left $(count_running actor) actors running"
  dc up -d --no-recreate --scale actor=5 2>&1 | grep -v -E '^(Creating|Starting) ' >&2 || true
  [[ $(count_running actor) == 5 ]] || fail "the killed actor did not restart"
  id=$(dc ps -q actor | sed -n 1p)
  docker network disconnect "$NETWORK" "$id"
  ! docker exec "$id" timeout 3 getent hosts replay >/dev/null || fail "$id still resolves replay when cut off"
  docker network connect "$NETWORK" "$id"
  docker exec "$id" getent hosts replay >/dev/null || fail "$id does not resolve replay after reconnecting"
  log "kill -9 + restart of an actor, network cut-off + reconnect: ok"
  dc down -v --remove-orphans --timeout 10 >/dev/null 2>&1
  compose_files=(-f compose.yaml)
  phase_done plumbing
}

# --- stack phase ------------------------------------------------------------------------------
# How the test reads training status over gRPC (replay's TrainingStatusService). Defaults assume
# the launcher's `lunar-grasp status --json`, shipped in the replay image, printing the
# TrainingStatus message as JSON ({"global_env_steps": N, "gradient_steps": N, "actors": [...]});
# override with these variables (or edit here) once the status command is final.
LG_STATUS_SERVICE=${LG_STATUS_SERVICE:-replay}
LG_STATUS_CMD=${LG_STATUS_CMD:-lunar-grasp status --endpoint=http://127.0.0.1:50051 --json}
LG_STATUS_ENV_STEPS=${LG_STATUS_ENV_STEPS:-global_env_steps}
LG_STATUS_GRAD_STEPS=${LG_STATUS_GRAD_STEPS:-gradient_steps}
LG_STATUS_ACTORS=${LG_STATUS_ACTORS:-live_actors}

# Prints "env_steps gradient_steps actor_count" from one status query over gRPC.
status_numbers() {
  local json
  # shellcheck disable=SC2086 # the command is a word list by design
  json=$(dc exec -T "$LG_STATUS_SERVICE" $LG_STATUS_CMD) || return 1
  "$PY" -c '
import json, sys
def get(d, path):
    for k in path.split("."):
        d = d[k]
    return d
s = json.loads(sys.argv[1])
actors = get(s, sys.argv[4])
print(int(get(s, sys.argv[2])), int(get(s, sys.argv[3])), actors if isinstance(actors, int) else len(actors))
' "$json" "$LG_STATUS_ENV_STEPS" "$LG_STATUS_GRAD_STEPS" "$LG_STATUS_ACTORS"
}

# shellcheck source=deploy/test-lib.sh
source "$ROOT/deploy/test-lib.sh" # wait_progress

# Every subcommand and --flag that compose.yaml passes must appear in that subcommand's --help.
cli_contract_gaps() {
  local s sub flags f help gaps=()
  for s in "${SERVICES[@]}"; do
    read -r sub flags < <(dc config | "$PY" -c '
import sys, yaml
cmd = yaml.safe_load(sys.stdin)["services"][sys.argv[1]]["command"]
print(cmd[0], " ".join(a.split("=")[0] for a in cmd[1:] if a.startswith("--")))' "$s")
    if ! help=$(docker run --rm --network none "$IMAGE_PREFIX/$s:latest" "$sub" --help 2>&1); then
      gaps+=("$s: no '$sub' subcommand")
      continue
    fi
    for f in $flags; do grep -q -- "$f" <<<"$help" || gaps+=("$s $sub: no $f"); done
  done
  read -r s sub _ <<<"$LG_STATUS_CMD"
  help=$(docker run --rm --network none --entrypoint "$s" "$IMAGE_PREFIX/$LG_STATUS_SERVICE:latest" "$sub" --help \
    2>&1) || help=
  grep -q -- --json <<<"$help" ||
    gaps+=("status command '$LG_STATUS_CMD' not available in the $LG_STATUS_SERVICE image")
  ((${#gaps[@]} == 0)) || printf '%s\n' "${gaps[@]}"
}

phase_stack() {
  local gaps
  gaps=$(cli_contract_gaps)
  if [[ -n $gaps ]]; then
    log "binaries lack what compose.yaml uses:"$'\n'"$gaps"
    [[ ${LG_REQUIRE_STACK:-0} == 1 ]] && fail "stack phase required (LG_REQUIRE_STACK=1)"
    phase_skipped stack "the binaries lack what compose.yaml uses"
    return 0
  fi
  dc up -d --scale actor=3 2>&1 | grep -v -E '^(Creating|Starting) ' >&2 || true
  wait_healthy "$STACK_TIMEOUT"
  local env grad
  read -r env grad < <(wait_progress 3 0 0) || exit 1
  log "3 actors report; env steps $env, gradient steps $grad"
  # Roles: the actors' token may insert and read weights, not read the status.
  local denied
  denied=$(dc exec -T -e LUNAR_GRASP_OPERATOR_TOKEN= -e LUNAR_GRASP_TOKEN="$LG_ACTOR_TOKEN" replay \
    lunar-grasp status --endpoint=http://127.0.0.1:50051 --json 2>&1) && fail "the actor token read the status: $denied"
  grep -q "PermissionDenied\|may not call" <<<"$denied" || fail "the actor token's status call: $denied"
  log "the actor token is refused the operator's status call (PERMISSION_DENIED)"
  read -r env grad < <(wait_progress 3 "$env" "$grad") || exit 1
  log "progress: env steps $env, gradient steps $grad"
  dc up -d --no-recreate --scale actor=5 2>&1 | grep -v -E '^(Creating|Starting) ' >&2 || true
  read -r env grad < <(wait_progress 5 "$env" "$grad") || exit 1
  log "5 actors report after scaling; env steps $env, gradient steps $grad"
  phase_done stack
}

# Replay and 3 real actors without the learner, in both transports: each actor stays up and logs
# finished episodes (LG_ACTOR_PROGRESS, a pattern of the actor's episode log line) within the
# time, i.e. it steps its environment while connected to replay. Runs when replay `serve` and
# actor `run` accept compose.yaml's flags (the learner may still lack `train`).
LG_ACTOR_PROGRESS=${LG_ACTOR_PROGRESS:-episode=[0-9]+ ep_rew=}
# Whether actor container $1 logged a finished episode. `grep -c` reads the whole log: `grep -q`
# would exit at the first match and, under pipefail, the SIGPIPE of a long `docker logs` would
# read as "no episode" once the log outgrew a pipe's buffer.
logged_progress() { docker logs "$1" 2>&1 | grep -cE "$LG_ACTOR_PROGRESS" >/dev/null; }
show_silent_actors() { # the state and last log lines of each actor without a finished episode
  local id
  for id in $(dc ps -q actor); do
    logged_progress "$id" && continue
    log "actor ${id:0:12} ($(docker inspect -f '{{.State.Status}} exit={{.State.ExitCode}}' "$id")) logged:"
    docker logs --tail 30 "$id" >&2 2>&1 || true
  done
}
phase_actors() {
  local gaps transport id deadline missing
  gaps=$(cli_contract_gaps | grep -E '^(replay|actor)' || true)
  if [[ -n $gaps ]]; then
    phase_skipped actors "replay/actor lack: $gaps"
    return 0
  fi
  for transport in grpc iceoryx2; do
    LG_CONFIG=$ACTORS_CONFIG LG_TRANSPORT=$transport dc up -d --scale actor=3 replay actor 2>&1 | grep -v -E '^(Creating|Starting) ' >&2 || true
    wait_healthy 90
    deadline=$((SECONDS + STACK_TIMEOUT))
    while :; do
      missing=0
      for id in $(dc ps -q actor); do
        logged_progress "$id" || missing=$((missing + 1))
      done
      ((missing == 0)) && break
      if [[ $(count_running actor) != 3 ]]; then
        show_silent_actors
        fail "$transport: an actor exited before every actor finished an episode"
      fi
      if ((SECONDS >= deadline)); then
        show_silent_actors
        fail "$transport: $missing of 3 actors logged no finished episode in $STACK_TIMEOUT s"
      fi
      sleep 2
    done
    [[ $(count_running actor) == 3 ]] || fail "$transport: an actor died"
    log "$transport: replay + 3 actors up, every actor finishing episodes"
    dc down -v --remove-orphans --timeout 10 >/dev/null 2>&1
  done
  phase_done actors
}

# Faults of issue 6 on the running stack (5 actors, gRPC), LG_FAULT_TESTS=1. Status must mark
# a dead or cut-off actor gone within LG_GONE_S; the others, the learner and replay go on.
LG_GONE_S=${LG_GONE_S:-30}
# Waits until status shows $1 live actors (training need not advance); prints the seconds taken.
wait_live() {
  local want=$1 t=$SECONDS env grad actors
  while :; do
    if read -r env grad actors < <(status_numbers 2>/dev/null) && ((actors == want)); then
      echo $((SECONDS - t))
      return 0
    fi
    ((SECONDS - t < LG_GONE_S)) || fail "status did not show $want live actors within $LG_GONE_S s (last: ${actors:-?})"
    sleep 1
  done
}
phase_faults() {
  local env grad id took container since
  read -r env grad < <(wait_progress 5 0 0) || exit 1
  id=$(kill_actor)
  took=$(wait_live 4) || exit 1
  read -r env grad < <(wait_progress 4 "$env" "$grad") || exit 1
  log "kill -9 of actor ${id:0:12}: status shows it gone after ${took} s, training goes on (env $env, grad $grad)"
  dc up -d --no-recreate --scale actor=5 2>&1 | grep -v -E '^(Creating|Starting) ' >&2 || true
  read -r env grad < <(wait_progress 5 "$env" "$grad") || exit 1
  log "restarted actor rejoined: 5 actors (env $env, grad $grad)"
  id=$(dc ps -q actor | sed -n 1p)
  docker network disconnect "$NETWORK" "$id"
  took=$(wait_live 4) || exit 1
  read -r env grad < <(wait_progress 4 "$env" "$grad") || exit 1
  log "actor ${id:0:12} cut off the network: gone after ${took} s, the others go on (env $env, grad $grad)"
  docker network connect "$NETWORK" "$id"
  read -r env grad < <(wait_progress 5 "$env" "$grad") || exit 1
  log "it reconnected and rejoined: 5 actors (env $env, grad $grad)"
  container=$(dc ps -q learner)
  docker kill -s KILL "$container" >/dev/null
  docker wait "$container" >/dev/null || true
  dc start learner >/dev/null 2>&1
  read -r env grad < <(wait_progress 5 "$env" "$grad") || exit 1
  docker logs "$container" 2>&1 | grep -E 'resumed.*n_updates=[1-9]' >&2 ||
    fail "the restarted learner did not resume from a checkpoint"
  log "learner killed and resumed from its checkpoint: gradient steps went on to $grad"
  container=$(dc ps -q replay)
  since=$(date -u +%Y-%m-%dT%H:%M:%S)
  dc restart -t 30 replay >/dev/null 2>&1
  read -r env grad < <(wait_progress 5 "$env" "$grad") || exit 1
  docker logs --since "$since" "$container" 2>&1 | grep -E 'restored [1-9][0-9]* transitions' >&2 ||
    fail "the restarted replay service restored nothing"
  log "replay restarted from its checkpoint: actors and learner reconnected (env $env, grad $grad)"
  phase_done faults
}

# Every preset deploys (issue 36): vision_fast, whose config names its perception network
# relative to itself (weights/perception.safetensors, bundled in the images beside the mounted
# config), runs with 2 actors over gRPC until its actors insert and its learner steps; then a
# config naming a missing file stops the actor at start with the field named.
PRESET=${LG_TEST_PRESET:-vision_fast}
phase_presets() {
  local env grad cfg=$TEST_DIR/preset.toml out
  sed -e 's/^learning_starts = .*/learning_starts = 300/' -e 's/^total_timesteps = .*/total_timesteps = 1000000/' \
    -e 's/^eval_every = .*/eval_every = 0/' "$ROOT/configs/$PRESET.toml" >"$cfg"
  dc down -v --remove-orphans --timeout 10 >/dev/null 2>&1 # a fresh run: no other preset's checkpoints
  LG_CONFIG=$cfg dc up -d --scale actor=2 2>&1 | grep -v -E '^(Creating|Starting) ' >&2 || true
  wait_healthy "$STACK_TIMEOUT"
  read -r env grad < <(LG_CONFIG=$cfg wait_progress 2 0 0) || exit 1
  log "$PRESET: 2 actors insert, the learner steps (env steps $env, gradient steps $grad)"
  read -r env grad < <(LG_CONFIG=$cfg wait_progress 2 "$env" "$grad") || exit 1
  log "$PRESET: progress: env steps $env, gradient steps $grad"
  LG_CONFIG=$cfg dc down -v --remove-orphans --timeout 10 >/dev/null 2>&1
  sed -e 's#^perception = .*#perception = "weights/absent.safetensors"#' "$cfg" >"$TEST_DIR/absent.toml"
  out=$(docker run --rm --network none -v "$TEST_DIR/absent.toml:/etc/lunar-grasp/configs/run.toml:ro" \
    "$IMAGE_PREFIX/actor:latest" run --config=/etc/lunar-grasp/configs/run.toml --endpoint=http://replay:50051 2>&1) &&
    fail "an actor started on a config naming a missing file"
  grep -q "env.vision.perception" <<<"$out" || fail "a missing file's error does not name the field: $out"
  log "a config naming a missing file: the actor stops at start naming env.vision.perception"
  phase_done presets
}

# Phases run as plain commands: in `phase && ...` bash would ignore `set -e` inside the phase.
t0=$SECONDS
phase_images
phase_plumbing
phase_actors
phase_stack
if [[ " ${ran[*]} " == *" stack "* && ${LG_FAULT_TESTS:-0} == 1 ]]; then
  phase_faults
else
  phase_skipped faults "needs the stack phase and LG_FAULT_TESTS=1"
fi
if [[ " ${ran[*]} " == *" stack "* ]]; then
  phase_presets
else
  phase_skipped presets "needs the stack phase"
fi
log "phases run: ${ran[*]:-none}; skipped: ${skipped[*]:-none}"
not_allowed=()
for p in ${skipped[@]+"${skipped[@]}"}; do
  [[ ,${LG_ALLOW_SKIP:-}, == *,"$p",* ]] || not_allowed+=("$p")
done
((${#not_allowed[@]} == 0)) ||
  fail "skipped phase(s) not in LG_ALLOW_SKIP='${LG_ALLOW_SKIP:-}': ${not_allowed[*]}"
log "all phases run passed in $((SECONDS - t0)) s${skipped[*]:+ (skipped, allowed by LG_ALLOW_SKIP: ${skipped[*]})}"
echo "compose: ${#ran[@]} passed, 0 failed, ${#skipped[@]} skipped"
