# The learner: one replica with checkpoint and log volumes. It serves no port: it samples from,
# and publishes weights and training status through, replay:50051. For a GPU node add a
# `nvidia.com/gpu: 1` limit and a CUDA-enabled image (not provided).
apiVersion: v1
kind: Service
metadata:
  name: learner
spec:
  clusterIP: None # governing Service of the StatefulSet (stable pod DNS); no ports
  selector: {app.kubernetes.io/name: learner}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: learner
spec:
  serviceName: learner
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: learner}
  template:
    metadata:
      labels: {app.kubernetes.io/name: learner, app.kubernetes.io/component: learner}
    spec:
      terminationGracePeriodSeconds: 120 # SIGTERM -> checkpoint
      securityContext: {runAsUser: 10001, runAsGroup: 10001, fsGroup: 10001, runAsNonRoot: true}
      containers:
        - name: learner
          image: lunar-grasp/learner
          imagePullPolicy: IfNotPresent
          args:
            - train
            - --config=/etc/lunar-grasp/configs/run.toml
            - --endpoint=http://replay:50051
            - --transport=grpc
            - --checkpoint-dir=/var/lib/lunar-grasp/checkpoints/learner
            - --log-dir=/var/lib/lunar-grasp/logs
            - --resume
          env:
            - {name: RUST_LOG, value: info}
            - {name: LG_RUN_ID, value: k8s}
            - {name: LG_TRANSPORT, value: grpc}
            - {name: LG_HEALTH_ADDR, value: "replay:50051"}
            - name: LUNAR_GRASP_LEARNER_TOKEN
              valueFrom: {secretKeyRef: {name: lunar-grasp-learner-token, key: token, optional: true}}
          readinessProbe:
            exec: {command: [lg-healthcheck]}
            periodSeconds: 5
            timeoutSeconds: 4
          livenessProbe:
            exec: {command: [lg-healthcheck]}
            initialDelaySeconds: 60
            periodSeconds: 10
            timeoutSeconds: 4
            failureThreshold: 6
          resources:
            requests: {cpu: "2", memory: 4Gi}
            limits: {memory: 16Gi}
          volumeMounts:
            - {name: checkpoints, mountPath: /var/lib/lunar-grasp/checkpoints}
            - {name: logs, mountPath: /var/lib/lunar-grasp/logs}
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
          requests: {storage: 10Gi}
    - metadata:
        name: logs
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 5Gi}
