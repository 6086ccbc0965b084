# Distributed training on one Docker host: replay + learner + N actors.
#   bash deploy/build-images.sh                       # images (no registry: built here)
#   docker-compose -f deploy/compose.yaml up -d --scale actor=4
#   LG_TRANSPORT=iceoryx2 LG_SHM_SECRET=<64 hex> docker-compose -f deploy/compose.yaml up -d --scale actor=4
# Transport: gRPC over the private bridge network by default; iceoryx2 shared memory when
# LG_TRANSPORT=iceoryx2 (every service joins replay's IPC namespace, so /dev/shm is one tmpfs,
# and mounts the same iceoryx2 volume at /tmp/iceoryx2). See deploy/README.md.
# The run's config: LG_CONFIG (default ../configs/quick.toml), mounted as
# /etc/lunar-grasp/configs/run.toml beside the image's copy of configs/, so the files a preset
# names relative to itself (vision_fast's weights/perception.safetensors) are found:
#   LG_CONFIG=../configs/vision_fast.toml docker-compose -f deploy/compose.yaml up -d --scale actor=2

x-service: &service
  restart: ${LG_RESTART:-unless-stopped}
  networks: [training]
  logging:
    driver: json-file
    options: {max-size: 10m, max-file: "3"}

x-env: &env
  RUST_LOG: ${RUST_LOG:-info}
  LG_RUN_ID: ${LG_RUN_ID:-default}
  NO_COLOR: "1" # plain log lines in docker logs
  LG_TRANSPORT: ${LG_TRANSPORT:-grpc}
  # Bearer tokens (>= 16 printable characters each): one per role, LG_ACTOR_TOKEN,
  # LG_LEARNER_TOKEN and LG_OPERATOR_TOKEN, each given only to the services of its role; or
  # LG_TOKEN alone, shared by every service (it holds every role). Replay listens on 0.0.0.0
  # inside the network and refuses to start without any.
  LUNAR_GRASP_TOKEN: ${LG_TOKEN:-}
  # LG_TRANSPORT=iceoryx2: the run's shared-memory secret (64 hex characters), given to every
  # service; each iceoryx2 message is sealed with it and the services refuse to start without it:
  #   export LG_SHM_SECRET=$(head -c 32 /dev/urandom | od -An -tx1 | tr -d ' \n')
  LUNAR_GRASP_SHM_SECRET: ${LG_SHM_SECRET:-}

services:
  replay:
    <<: *service
    image: ${IMAGE_PREFIX:-lunar-grasp}/replay:${LG_TAG:-latest}
    command:
      - serve
      - --listen=0.0.0.0:50051
      - --transport=${LG_TRANSPORT:-grpc}
      - --checkpoint-dir=/var/lib/lunar-grasp/checkpoints/replay
      - --config=/etc/lunar-grasp/configs/run.toml
      # /metrics has no token: allowed beyond loopback, reachable inside the compose network only.
      - --metrics-listen=0.0.0.0:9464
      - --metrics-allow-remote
    environment:
      <<: *env
      # Replay accepts each role's token for that role's calls only.
      LUNAR_GRASP_ACTOR_TOKEN: ${LG_ACTOR_TOKEN:-}
      LUNAR_GRASP_LEARNER_TOKEN: ${LG_LEARNER_TOKEN:-}
      # The operator's: `lunar-grasp status` in this container uses it.
      LUNAR_GRASP_OPERATOR_TOKEN: ${LG_OPERATOR_TOKEN:-}
    # Prometheus scrapes replay:9464/metrics from inside the network (no host port).
    expose: ["9464"]
    # Owner of the shared IPC namespace and /dev/shm (Docker's default 64 MB is too small).
    ipc: shareable
    shm_size: ${LG_SHM_SIZE:-2gb}
    ports:
      # Loopback only; LG_REPLAY_PORT= (empty) picks a free port.
      - 127.0.0.1:${LG_REPLAY_PORT-50051}:50051
    volumes:
      - checkpoints:/var/lib/lunar-grasp/checkpoints
      - iceoryx2:/tmp/iceoryx2
      - ${LG_CONFIG:-../configs/quick.toml}:/etc/lunar-grasp/configs/run.toml:ro
    healthcheck:
      # The standard gRPC health check (grpc.health.v1), answered SERVING once replay serves.
      test: [CMD, replay, health, --addr=http://127.0.0.1:50051]
      interval: 5s
      timeout: 4s
      retries: 3
      start_period: 30s
    stop_grace_period: 60s # SIGTERM -> checkpoint

  learner:
    <<: *service
    image: ${IMAGE_PREFIX:-lunar-grasp}/learner:${LG_TAG:-latest}
    command:
      - train
      - --config=/etc/lunar-grasp/configs/run.toml
      - --endpoint=http://replay:50051
      - --transport=${LG_TRANSPORT:-grpc}
      - --checkpoint-dir=/var/lib/lunar-grasp/checkpoints/learner
      - --log-dir=/var/lib/lunar-grasp/logs
      - --resume
    environment:
      <<: *env
      # Healthy while the replay service is reachable (the learner serves no port of its own:
      # it publishes weights and training status through replay).
      LG_HEALTH_ADDR: replay:50051
      LUNAR_GRASP_LEARNER_TOKEN: ${LG_LEARNER_TOKEN:-}
    ipc: service:replay
    depends_on:
      replay: {condition: service_healthy}
    volumes:
      - checkpoints:/var/lib/lunar-grasp/checkpoints
      - logs:/var/lib/lunar-grasp/logs
      - iceoryx2:/tmp/iceoryx2
      - ${LG_CONFIG:-../configs/quick.toml}:/etc/lunar-grasp/configs/run.toml:ro
    healthcheck:
      test: [CMD, lg-healthcheck]
      interval: 5s
      timeout: 4s
      retries: 3
      start_period: 60s
    stop_grace_period: 120s # SIGTERM -> checkpoint

  actor:
    # Scaled with --scale actor=N: no container_name, no host ports. The image's entrypoint gives
    # each replica a unique --actor-id (a lease in the shared iceoryx2 volume).
    <<: *service
    image: ${IMAGE_PREFIX:-lunar-grasp}/actor:${LG_TAG:-latest}
    command:
      - run
      - --config=/etc/lunar-grasp/configs/run.toml
      - --endpoint=http://replay:50051
      - --transport=${LG_TRANSPORT:-grpc}
    environment:
      <<: *env
      # Healthy while the replay service is reachable.
      LG_HEALTH_ADDR: replay:50051
      LUNAR_GRASP_ACTOR_TOKEN: ${LG_ACTOR_TOKEN:-}
    ipc: service:replay
    depends_on:
      replay: {condition: service_healthy}
    cpus: ${LG_ACTOR_CPUS:-1.0}
    volumes:
      - iceoryx2:/tmp/iceoryx2
      - ${LG_CONFIG:-../configs/quick.toml}:/etc/lunar-grasp/configs/run.toml:ro
    healthcheck:
      test: [CMD, lg-healthcheck]
      interval: 10s
      timeout: 4s
      retries: 3
      start_period: 30s
    stop_grace_period: 20s

networks:
  training:
    driver: bridge

volumes:
  checkpoints:
  logs:
  iceoryx2:
