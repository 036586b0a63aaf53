# Train the model (the recipe of docs/data-and-training.md: the RoI proposer, then the dynamics GNN)
# on several GPU pods at once: an Indexed Job whose pod i is torchrun's node i, one rank per GPU,
# NCCL between them. --batch stays the global batch (each of the NUM_NODES x GPUS_PER_NODE ranks takes
# an even share of it; it must divide by them), so the recipe trains as on one GPU, only sooner.
# Every rank reads the dataset from the shared volume the simulate Job wrote; rank 0 alone writes
# checkpoints and train_log.csv to /data/runs/v1. A pod that fails takes the run down (a collective
# cannot finish without it); the Job retries it and every rank resumes from the latest checkpoint
# (weights and step; the optimiser restarts). Pods find node 0 through the headless Service below
# (an Indexed Job's pod i is named lgbnd-train-i; subdomain lgbnd-train makes it resolvable).
apiVersion: v1
kind: Service
metadata:
  name: lgbnd-train
  labels: {app: lgbnd, component: train}
spec:
  clusterIP: None
  selector: {app: lgbnd, component: train}
  ports:
    - {name: rendezvous, port: 29500, targetPort: rendezvous}
---
apiVersion: batch/v1
kind: Job
metadata:
  name: lgbnd-train
  labels: {app: lgbnd, component: train}
spec:
  completionMode: Indexed
  completions: 2           # = NUM_NODES: all pods run at once, as one training run
  parallelism: 2
  backoffLimit: 6          # retries of the whole run, each resuming from its latest checkpoint
  template:
    metadata:
      labels: {app: lgbnd, component: train}
    spec:
      subdomain: lgbnd-train
      restartPolicy: Never
      containers:
        - name: train
          # deploy/Dockerfile built with --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu126
          image: ghcr.io/lgbnd/lgbnd:0.1.0-cuda
          env:
            - name: NUM_NODES
              value: "2"
            - name: GPUS_PER_NODE
              value: "1"
            - name: OMP_NUM_THREADS
              value: "1"
          ports:
            - {name: rendezvous, containerPort: 29500}
          command: ["/bin/sh", "-c"]
          args:
            - |
              set -e
              torchrun --nnodes "${NUM_NODES}" --nproc-per-node "${GPUS_PER_NODE}" --node-rank "${JOB_COMPLETION_INDEX}" --master-addr lgbnd-train-0.lgbnd-train --master-port 29500 -m lgbnd.cli train roi --data /data/train --out /data/runs/v1/roi --steps 3000 --batch 8 --device cuda --checkpoint-every 250
              torchrun --nnodes "${NUM_NODES}" --nproc-per-node "${GPUS_PER_NODE}" --node-rank "${JOB_COMPLETION_INDEX}" --master-addr lgbnd-train-0.lgbnd-train --master-port 29500 -m lgbnd.cli train dynamics --base /data/runs/v1/roi/final --data /data/train --out /data/runs/v1/dyn --steps 20000 --batch 8 --region proposer --noise 5e-4 --pushforward 0.5 --loss-weighting window --feature-floor 1e-3 --carry-prior --device cuda --checkpoint-every 250
          resources:   # one GPU per pod here (GPUS_PER_NODE): the device plugin makes it the pod's cuda:0
            requests: {cpu: "4", memory: 16Gi, nvidia.com/gpu: "1"}
            limits: {memory: 32Gi, nvidia.com/gpu: "1"}
          volumeMounts:
            - {name: data, mountPath: /data}
            - {name: shm, mountPath: /dev/shm}   # NCCL and torch's shared memory need more than the default 64 MiB
      tolerations:
        - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: lgbnd-data   # the simulate Job's ReadWriteMany volume
        - name: shm
          emptyDir: {medium: Memory, sizeLimit: 2Gi}
