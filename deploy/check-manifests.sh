#!/usr/bin/env bash
# Checks the deployment files without a cluster: yamllint, `docker-compose config` of each mode,
# `docker stack config` of the Swarm stack,
# Kubernetes schemas (kubernetes-validate --strict, schemas bundled, offline), the consistency
# checks of deploy/check_manifests.py, and `kubectl kustomize` where kubectl exists.
# Tools go into a venv under target/deploy (PyPI), so a fresh machine needs only python3.
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
cd "$ROOT"
VENV=target/deploy/venv
log() { echo "[check-manifests] $*" >&2; }

if [[ ! -x $VENV/bin/kubernetes-validate || ! -x $VENV/bin/yamllint ]]; then
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install -q --disable-pip-version-check yamllint==1.38.0 kubernetes-validate==1.37.0 pyyaml
fi

"$VENV/bin/yamllint" --strict -c deploy/.yamllint deploy/
log "yamllint: ok"

for transport in grpc iceoryx2; do
  LG_TRANSPORT=$transport docker-compose -f deploy/compose.yaml config -q
done
docker-compose -f deploy/compose.yaml -f deploy/test/plumbing.yaml config -q
log "docker-compose config (grpc, iceoryx2, plumbing): ok"
LG_ACTOR_TOKEN_FILE=/dev/null LG_LEARNER_TOKEN_FILE=/dev/null LG_OPERATOR_TOKEN_FILE=/dev/null \
  docker stack config -c deploy/stack.yaml >/dev/null
log "docker stack config (Swarm): ok"

k8s_files=()
for f in deploy/k8s/*.yaml; do [[ $f == */kustomization.yaml ]] || k8s_files+=("$f"); done
"$VENV/bin/kubernetes-validate" --strict --quiet "${k8s_files[@]}"
log "kubernetes-validate --strict (${#k8s_files[@]} files): ok"

"$VENV/bin/python" deploy/check_manifests.py >&2

if command -v kubectl >/dev/null; then
  kubectl kustomize deploy/k8s >/dev/null
  log "kubectl kustomize: ok"
fi

if command -v shellcheck >/dev/null; then
  shellcheck deploy/*.sh scripts/stack.sh scripts/learning_gate.sh scripts/scaling.sh .ci/run
  log "shellcheck: ok"
else
  log "shellcheck not installed: scripts not linted"
fi
