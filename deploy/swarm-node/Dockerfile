# A Docker engine in a container: one node of deploy/test-swarm.sh's three-node swarm
# (docker-in-docker on the project's local base image; nothing is pulled). Debian's docker.io
# (dockerd, containerd, runc), iptables for the overlay network's rules, fuse-overlayfs as the
# nested storage driver (overlay2 cannot stack on the outer engine's storage).
ARG BASE_IMAGE=lunar-grasp/base:bookworm
FROM ${BASE_IMAGE}
RUN apt-get update -qq \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
      docker.io iptables fuse-overlayfs iproute2 procps >/dev/null \
 && rm -rf /var/lib/apt/lists/* /var/cache/apt/*
ENTRYPOINT ["/usr/sbin/dockerd"]
