# Distributed training on Docker Swarm: replay + learner + N actors over gRPC (Swarm services
# cannot share an IPC namespace, so iceoryx2 is for compose.yaml on one host). One node or many:
#   docker swarm init --advertise-addr <manager ip>     # once; other hosts `docker swarm join`
#   bash deploy/build-images.sh                         # on every node (no registry here)
#   for r in actor learner operator; do                 # a token per role, >= 16 characters
#     head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \n' >/root/lg_$r.token; done
#   LG_ACTOR_TOKEN_FILE=/root/lg_actor.token LG_LEARNER_TOKEN_FILE=/root/lg_learner.token \
#   LG_OPERATOR_TOKEN_FILE=/root/lg_operator.token LG_CONFIG=$PWD/configs/quick.toml \
#     docker stack deploy --resolve-image never -c deploy/stack.yaml lg
#   docker service scale lg_actor=8
#   docker exec "$(docker ps -q -f name=lg_replay)" lunar-grasp status --endpoint=http://127.0.0.1:50051
#   docker stack rm lg
# Placement (LG_*_CONSTRAINT) and the tokens as Swarm secrets across hosts: deploy/README.md.
version: "3.8"

x-env: &env
  RUST_LOG: ${RUST_LOG:-info}
  LG_RUN_ID: ${LG_RUN_ID:-default}
  NO_COLOR: "1" # plain log lines in docker service logs

x-logging: &logging
  driver: json-file
  options: {max-size: 10m, max-file: "3"}

services:
  replay:
    image: ${IMAGE_PREFIX:-lunar-grasp}/replay:${LG_TAG:-latest}
    command:
      - serve
      - --listen=0.0.0.0:50051
      - --transport=grpc
      - --checkpoint-dir=/var/lib/lunar-grasp/checkpoints/replay
      - --config=/etc/lunar-grasp/configs/run.toml
      # /metrics has no token: allowed beyond loopback, reachable inside the overlay network only.
      - --metrics-listen=0.0.0.0:9464
      - --metrics-allow-remote
    environment:
      <<: *env
      # Each role's token (Swarm secrets: tmpfs files in the task), accepted for that role's
      # calls only; the operator's is also what `lunar-grasp status` in this task uses.
      LUNAR_GRASP_ACTOR_TOKEN_FILE: /run/secrets/lg_actor_token
      LUNAR_GRASP_LEARNER_TOKEN_FILE: /run/secrets/lg_learner_token
      LUNAR_GRASP_OPERATOR_TOKEN_FILE: /run/secrets/lg_operator_token
    secrets: [lg_actor_token, lg_learner_token, lg_operator_token]
    configs:
      - {source: run_toml, target: /etc/lunar-grasp/configs/run.toml}
    volumes:
      # A node-local volume: pin replay to one node (LG_REPLAY_CONSTRAINT) so a rescheduled task
      # finds its checkpoint.
      - checkpoints:/var/lib/lunar-grasp/checkpoints
    networks: [training]
    logging: *logging
    healthcheck:
      # The standard gRPC health check (grpc.health.v1), answered SERVING once replay serves.
      test: [CMD, replay, health, --addr=http://127.0.0.1:50051]
      interval: 5s
      timeout: 4s
      retries: 3
      start_period: 30s
    stop_grace_period: 60s # SIGTERM -> final checkpoint
    deploy:
      replicas: 1
      # `replay` resolves to the task's own address (no virtual IP: one replica needs no load
      # balancing, and the VIP needs the kernel's IPVS, which not every host has); clients
      # resolve it again when they reconnect to a rescheduled task.
      endpoint_mode: dnsrr
      restart_policy: {condition: any, delay: 2s}
      placement:
        constraints: ["${LG_REPLAY_CONSTRAINT:-node.role == manager}"]

  learner:
    image: ${IMAGE_PREFIX:-lunar-grasp}/learner:${LG_TAG:-latest}
    command:
      - train
      - --config=/etc/lunar-grasp/configs/run.toml
      - --endpoint=http://replay:50051
      - --transport=grpc
      - --checkpoint-dir=/var/lib/lunar-grasp/checkpoints/learner
      - --log-dir=/var/lib/lunar-grasp/logs
      - --resume
    environment:
      <<: *env
      # Healthy while the replay service is reachable (the learner serves no port of its own).
      LG_HEALTH_ADDR: replay:50051
      LUNAR_GRASP_LEARNER_TOKEN_FILE: /run/secrets/lg_learner_token
    secrets: [lg_learner_token]
    configs:
      - {source: run_toml, target: /etc/lunar-grasp/configs/run.toml}
    volumes:
      - checkpoints:/var/lib/lunar-grasp/checkpoints
      - logs:/var/lib/lunar-grasp/logs
    networks: [training]
    logging: *logging
    healthcheck:
      test: [CMD, lg-healthcheck]
      interval: 5s
      timeout: 4s
      retries: 3
      start_period: 60s
    stop_grace_period: 120s # SIGTERM -> checkpoint
    deploy:
      replicas: 1
      restart_policy: {condition: any, delay: 2s}
      placement:
        constraints: ["${LG_LEARNER_CONSTRAINT:-node.role == manager}"]

  actor:
    image: ${IMAGE_PREFIX:-lunar-grasp}/actor:${LG_TAG:-latest}
    command:
      - run
      - --config=/etc/lunar-grasp/configs/run.toml
      - --endpoint=http://replay:50051
      - --transport=grpc
    environment:
      <<: *env
      # The replica's slot (1..N, kept when Swarm replaces a failed task) is its actor id.
      LG_ACTOR_ID: "{{.Task.Slot}}"
      LG_HEALTH_ADDR: replay:50051
      LUNAR_GRASP_ACTOR_TOKEN_FILE: /run/secrets/lg_actor_token
    secrets: [lg_actor_token]
    configs:
      - {source: run_toml, target: /etc/lunar-grasp/configs/run.toml}
    networks: [training]
    logging: *logging
    healthcheck:
      test: [CMD, lg-healthcheck]
      interval: 10s
      timeout: 4s
      retries: 3
      start_period: 30s
    stop_grace_period: 20s
    deploy:
      replicas: ${LG_ACTORS:-3}
      restart_policy: {condition: any, delay: 2s}
      resources:
        limits: {cpus: "${LG_ACTOR_CPUS:-1.0}"}
      placement:
        constraints: ["${LG_ACTOR_CONSTRAINT:-node.platform.os == linux}"]

networks:
  training:
    driver: overlay
    # Add `encrypted: "true"` under driver_opts across untrusted networks (IPsec between nodes).
    attachable: true

volumes:
  checkpoints:
  logs:

secrets:
  lg_actor_token:
    file: ${LG_ACTOR_TOKEN_FILE:?set LG_ACTOR_TOKEN_FILE to a file holding the actors' token}
  lg_learner_token:
    file: ${LG_LEARNER_TOKEN_FILE:?set LG_LEARNER_TOKEN_FILE to a file holding the learner's token}
  lg_operator_token:
    file: ${LG_OPERATOR_TOKEN_FILE:?set LG_OPERATOR_TOKEN_FILE to a file holding the operators' token}

configs:
  # The run's config, placed beside the image's copy of configs/ (relative names resolve there).
  run_toml:
    file: ${LG_CONFIG:-../configs/quick.toml}
