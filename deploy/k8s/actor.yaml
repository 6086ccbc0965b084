# Actors: any number, spread over the nodes, each connecting to replay over gRPC. A StatefulSet
# (started in parallel, no volumes) only for its stable pod names actor-0, actor-1, ...: the
# image's entrypoint turns the ordinal into --actor-id. Scale:
#   kubectl -n lunar-grasp scale statefulset/actor --replicas=N
apiVersion: v1
kind: Service
metadata:
  name: actor
spec:
  clusterIP: None # governing Service of the StatefulSet; actors serve no port
  selector: {app.kubernetes.io/name: actor}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: actor
spec:
  serviceName: actor
  podManagementPolicy: Parallel
  replicas: 3
  selector:
    matchLabels: {app.kubernetes.io/name: actor}
  template:
    metadata:
      labels: {app.kubernetes.io/name: actor, app.kubernetes.io/component: actor}
    spec:
      terminationGracePeriodSeconds: 20
      securityContext: {runAsUser: 10001, runAsGroup: 10001, runAsNonRoot: true}
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels: {app.kubernetes.io/name: actor}
      containers:
        - name: actor
          image: lunar-grasp/actor
          imagePullPolicy: IfNotPresent
          args:
            - run
            - --config=/etc/lunar-grasp/configs/run.toml
            - --endpoint=http://replay:50051
            - --transport=grpc
          env:
            - {name: RUST_LOG, value: info}
            - {name: LG_RUN_ID, value: k8s}
            - {name: LG_TRANSPORT, value: grpc}
            - {name: LG_HEALTH_ADDR, value: "replay:50051"}
            - name: LG_ACTOR_ID
              valueFrom: {fieldRef: {fieldPath: metadata.name}}
            - name: LUNAR_GRASP_ACTOR_TOKEN
              valueFrom: {secretKeyRef: {name: lunar-grasp-actor-token, key: token, optional: true}}
          readinessProbe:
            exec: {command: [lg-healthcheck]}
            periodSeconds: 10
            timeoutSeconds: 4
          resources:
            # One inference thread per actor: one CPU each, so actors never oversubscribe a node.
            requests: {cpu: "1", memory: 1Gi}
            limits: {cpu: "1", memory: 4Gi}
          volumeMounts:
            - name: run-config
              mountPath: /etc/lunar-grasp/configs/run.toml
              subPath: run.toml
              readOnly: true
      volumes:
        - {name: run-config, configMap: {name: run-config}}
