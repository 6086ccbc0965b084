#!/usr/bin/env bash
# Shorthand for the docker compose stack in deploy/compose.yaml (see deploy/README.md).
#   scripts/stack.sh build              build the images (deploy/build-images.sh)
#   scripts/stack.sh up [N]             start replay, learner and N actors (default 2)
#   scripts/stack.sh scale N            change the actor count, leaving replay and learner running
#   scripts/stack.sh status [ARGS]      status over gRPC (lunar-grasp status, replay container)
#   scripts/stack.sh logs [SERVICE]     follow the logs
#   scripts/stack.sh down [-v]          stop (SIGTERM: replay and learner checkpoint); -v deletes volumes
# Env: LG_TRANSPORT=grpc|iceoryx2, COMPOSE_PROJECT_NAME (default lunar-grasp), and the variables
# listed in deploy/README.md.
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
export COMPOSE_PROJECT_NAME=${COMPOSE_PROJECT_NAME:-lunar-grasp}
dc() { docker-compose -f "$ROOT/deploy/compose.yaml" "$@"; }
usage() { sed -n '2,10p' "$0" | sed 's/^# \{0,1\}//'; exit 2; }

cmd=${1:-}
shift || true
case $cmd in
  build) exec bash "$ROOT/deploy/build-images.sh" "$@" ;;
  up) dc up -d --scale "actor=${1:-2}" ;;
  scale) dc up -d --no-recreate --scale "actor=${1:?scale N}" ;;
  status) dc exec -T replay lunar-grasp status --endpoint=http://127.0.0.1:50051 "$@" ;;
  logs) dc logs -f --tail=100 "$@" ;;
  down) dc down --timeout 120 "$@" ;;
  *) usage ;;
esac
