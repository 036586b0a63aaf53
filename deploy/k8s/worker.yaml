# GPU model workers: each consumes the job streams of its models (consumer group "workers"),
# runs batches on its GPU (--device cuda) and answers through Redis. Scale with `kubectl scale` or an
# HPA on the stream lag. A killed pod's jobs are reclaimed by the others after --claim-idle-s.
# A pod whose GPU or torch build cannot run CUDA exits at start with one line saying why (it never
# falls back to the CPU); its heartbeat and the API's /readyz name the GPU each worker runs on.
# CPU workers instead: the image lgbnd:0.1.0, --device cpu, and neither the nvidia.com/gpu resources
# nor the toleration.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: lgbnd-worker
  labels: {app: lgbnd, component: worker}
spec:
  replicas: 2
  selector:
    matchLabels: {app: lgbnd, component: worker}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxUnavailable: 0, maxSurge: 1}
  template:
    metadata:
      labels: {app: lgbnd, component: worker}
    spec:
      terminationGracePeriodSeconds: 60   # SIGTERM: finish and acknowledge the batch in progress
      securityContext: {runAsNonRoot: true, runAsUser: 10001}
      containers:
        - name: worker
          # deploy/Dockerfile built with --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu126: the
          # CUDA torch wheel (with its CUDA runtime) is what makes the image use a GPU, not a CUDA base image
          image: ghcr.io/lgbnd/lgbnd:0.1.0-cuda
          command: ["/bin/sh", "-c"]
          args:
            - exec lgbnd worker --redis "$LGBND_REDIS_URL" --prefix "$LGBND_REDIS_PREFIX" --models-dir "$LGBND_MODELS_DIR" --claim-idle-s 10 --max-deliveries 3 --device cuda
          envFrom:
            - configMapRef: {name: lgbnd-config}
            - secretRef: {name: lgbnd-secrets}
          livenessProbe:   # the worker's heartbeat key must exist in Redis
            exec:
              command: ["python", "-m", "lgbnd_service.worker_probe"]
            initialDelaySeconds: 60
            periodSeconds: 20
            failureThreshold: 3
          resources:   # one GPU per pod: the device plugin makes it the pod's cuda:0
            requests: {cpu: "2", memory: 8Gi, nvidia.com/gpu: "1"}
            limits: {memory: 16Gi, nvidia.com/gpu: "1"}
      tolerations:
        - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
