#!/bin/bash
# Container health probe (installed as /usr/local/bin/lg-healthcheck).
#   lg-healthcheck [HOST:PORT]
# With LG_HEALTH_CMD set (e.g. "replay status --addr http://127.0.0.1:50051 --json"), runs it: an
# application-level probe over gRPC. Otherwise checks that HOST:PORT (default: $LG_HEALTH_ADDR)
# accepts a TCP connection (bash /dev/tcp: the image needs no extra tools).
set -euo pipefail
timeout_s=${LG_HEALTH_TIMEOUT:-3}
if [[ -n ${LG_HEALTH_CMD:-} ]]; then
  # shellcheck disable=SC2086 # the command is a word list by design
  exec timeout "$timeout_s" $LG_HEALTH_CMD >/dev/null
fi
addr=${1:-${LG_HEALTH_ADDR:?usage: lg-healthcheck HOST:PORT (or set LG_HEALTH_ADDR / LG_HEALTH_CMD)}}
host=${addr%:*}
port=${addr##*:}
# shellcheck disable=SC2016 # expanded by the inner bash
exec timeout "$timeout_s" bash -c 'exec 3<>"/dev/tcp/$0/$1"' "$host" "$port"
