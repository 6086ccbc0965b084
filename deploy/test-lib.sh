#!/usr/bin/env bash
# Shared by deploy/test-compose.sh and deploy/test-swarm.sh (sourced): waiting on training
# progress as `lunar-grasp status` reports it. The sourcing script defines `fail MSG` and
# `status_numbers` (prints "env_steps gradient_steps live_actors"), and sets STACK_TIMEOUT.

# Waits until status reports $1 actors and env and gradient steps beyond ($2, $3); prints the numbers.
wait_progress() {
  local want=$1 env0=$2 grad0=$3 deadline=$((SECONDS + STACK_TIMEOUT)) env grad actors
  while :; do
    if read -r env grad actors < <(status_numbers 2>/dev/null); then
      if ((actors == want && env > env0 && grad > grad0)); then
        echo "$env $grad"
        return 0
      fi
    fi
    ((SECONDS < deadline)) || fail "within $STACK_TIMEOUT s: wanted $want actors and env/gradient steps past $env0/$grad0; last status: ${actors:-?} actors, env ${env:-?}, grad ${grad:-?}"
    sleep 2
  done
}
