# Override for deploy/test-compose.sh's plumbing phase: every service runs `sleep` instead of its
# binary, so the compose wiring itself is tested whatever the binaries can do yet: scaling, the
# shared IPC namespace and /dev/shm, the shared iceoryx2 volume, service DNS, healthcheck gating.
x-sleep: &sleep
  entrypoint: [/usr/bin/tini, --, sleep]
  command: [infinity]
  healthcheck:
    test: [CMD, bash, -c, "test -w /dev/shm && test -w /tmp/iceoryx2"]
    interval: 1s
    timeout: 3s
    retries: 3
    start_period: 0s

services:
  replay: *sleep
  learner: *sleep
  actor: *sleep
