# The replay service: one replica with its checkpoint volume; actors and the learner reach it at
# replay:50051. gRPC only across hosts (iceoryx2 shared memory works only within one host).
apiVersion: v1
kind: Service
metadata:
  name: replay
spec:
  selector: {app.kubernetes.io/name: replay}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: grpc}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: replay
spec:
  serviceName: replay
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: replay}
  template:
    metadata:
      labels: {app.kubernetes.io/name: replay, app.kubernetes.io/component: replay}
      # Prometheus' pod discovery convention: scrape /metrics on the metrics port.
      annotations: {prometheus.io/scrape: "true", prometheus.io/port: "9464"}
    spec:
      terminationGracePeriodSeconds: 60 # SIGTERM -> checkpoint
      securityContext: {runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001, runAsNonRoot: true}
      containers:
        - name: replay
          image: lunar-grasp/replay
          imagePullPolicy: IfNotPresent
          args:
            - serve
            - --listen=0.0.0.0:50051
            - --transport=grpc
            - --checkpoint-dir=/var/lib/lunar-grasp/checkpoints/replay
            - --config=/etc/lunar-grasp/configs/run.toml
            - --run-id=k8s
            # /metrics has no token: allowed beyond loopback (the pod address; no Service port exposes it).
            - --metrics-listen=0.0.0.0:9464
            - --metrics-allow-remote
          env:
            - {name: RUST_LOG, value: info}
            - {name: LG_RUN_ID, value: k8s}
            - {name: LG_TRANSPORT, value: grpc}
            # Each role's token, accepted for that role's calls only (deploy/README.md).
            - name: LUNAR_GRASP_ACTOR_TOKEN
              valueFrom: {secretKeyRef: {name: lunar-grasp-actor-token, key: token, optional: true}}
            - name: LUNAR_GRASP_LEARNER_TOKEN
              valueFrom: {secretKeyRef: {name: lunar-grasp-learner-token, key: token, optional: true}}
            - name: LUNAR_GRASP_OPERATOR_TOKEN
              valueFrom: {secretKeyRef: {name: lunar-grasp-operator-token, key: token, optional: true}}
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: metrics, containerPort: 9464}
          # Kubernetes' native gRPC probes (grpc.health.v1; the health service needs no token).
          readinessProbe:
            grpc: {port: 50051, service: lunar_grasp.v1.Replay}
            periodSeconds: 5
            timeoutSeconds: 4
          livenessProbe:
            grpc: {port: 50051}
            initialDelaySeconds: 30
            periodSeconds: 10
            timeoutSeconds: 4
            failureThreshold: 6
          resources:
            requests: {cpu: "1", memory: 4Gi}
            limits: {memory: 16Gi}
          volumeMounts:
            - {name: checkpoints, mountPath: /var/lib/lunar-grasp/checkpoints}
            - name: run-config
              mountPath: /etc/lunar-grasp/configs/run.toml
              subPath: run.toml
              readOnly: true
      volumes:
        - {name: run-config, configMap: {name: run-config}}
  volumeClaimTemplates:
    - metadata:
        name: checkpoints
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 20Gi}
