# Multi-host deployment: kubectl apply -k deploy/k8s   (see deploy/README.md, "Beyond one machine")
# Actors reach replay over gRPC through the `replay` Service; scale them with
#   kubectl -n lunar-grasp scale statefulset/actor --replicas=32
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: lunar-grasp
labels:
  - pairs: {app.kubernetes.io/part-of: lunar-grasp}
# The run config every process reads (the same file format as configs/*.toml).
configMapGenerator:
  - name: run-config
    files: [run.toml]
resources:
  - namespace.yaml
  - replay.yaml
  - learner.yaml
  - actor.yaml
  - network-policy.yaml
# Point these at the registry the cluster pulls from (images built by deploy/build-images.sh,
# then `docker tag` + `docker push`, or loaded onto the nodes with `docker save | ctr import`).
images:
  - {name: lunar-grasp/replay, newTag: latest}
  - {name: lunar-grasp/learner, newTag: latest}
  - {name: lunar-grasp/actor, newTag: latest}
