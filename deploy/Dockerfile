# One Dockerfile, three images (build with --target): replay, learner, actor.
#   runtime  local Debian minbase (deploy/base-image.sh) + an unprivileged user + the health probe
#   replay   runtime + the replay binary (no libtorch: it never links it)
#   torch    runtime + libtorch's CPU run-time closure (found with ldd by deploy/build-images.sh)
#   learner  torch + the learner binary     actor  torch + the actor binary
# Every image carries configs/ (the presets and the weights they name, ~3 MB).
# learner and actor share the torch layer, so the engine stores libtorch once.
# The context is target/deploy/context, staged by deploy/build-images.sh (binaries built on the
# host; no registry or network is needed here). Written for the classic builder (no BuildKit).
ARG BASE_IMAGE=lunar-grasp/base:bookworm

FROM ${BASE_IMAGE} AS runtime
RUN echo 'lunar:x:10001:10001:lunar-grasp:/var/lib/lunar-grasp:/usr/sbin/nologin' >>/etc/passwd \
 && echo 'lunar:x:10001:' >>/etc/group \
 && mkdir -p /var/lib/lunar-grasp/checkpoints /var/lib/lunar-grasp/logs /tmp/iceoryx2 \
 && chown -R 10001:10001 /var/lib/lunar-grasp /tmp/iceoryx2
COPY healthcheck.sh /usr/local/bin/lg-healthcheck
# Every preset of configs/ with the files they name (configs/weights): the run's config is
# mounted beside them as /etc/lunar-grasp/configs/run.toml, so its relative names resolve here.
COPY configs/ /etc/lunar-grasp/configs/
WORKDIR /var/lib/lunar-grasp
USER 10001:10001
ENV RUST_LOG=info
LABEL org.opencontainers.image.source="lunar-grasp" org.opencontainers.image.licenses="Apache-2.0"

FROM runtime AS replay
# bin/ holds replay and, when built, the lunar-grasp launcher (status client; no libtorch either).
COPY bin/replay bin/lunar-grasp* /usr/local/bin/
# tini as PID 1 forwards SIGTERM (checkpoint on stop) and reaps zombies.
ENTRYPOINT ["/usr/bin/tini", "--", "/usr/local/bin/replay"]
CMD ["--help"]

FROM runtime AS torch
COPY torch-lib/ /opt/libtorch/lib/
# The binaries' rpath points at the build host's PyTorch wheel; inside the image libtorch lives here.
ENV LD_LIBRARY_PATH=/opt/libtorch/lib

FROM torch AS learner
COPY bin/learner /usr/local/bin/learner
ENTRYPOINT ["/usr/bin/tini", "--", "/usr/local/bin/learner"]
CMD ["--help"]

FROM torch AS actor
COPY bin/actor /usr/local/bin/actor
# lg-actor gives `actor run` a unique small --actor-id when none is passed (see the script).
COPY actor-entrypoint.sh /usr/local/bin/lg-actor
ENTRYPOINT ["/usr/bin/tini", "--", "/usr/local/bin/lg-actor"]
CMD ["--help"]
