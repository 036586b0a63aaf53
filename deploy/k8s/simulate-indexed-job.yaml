# Generate the L-GBND training set with SAPIEN, sharded across pods of an Indexed Job.
# Pod i (JOB_COMPLETION_INDEX) simulates the beds b with b % NUM_SHARDS == i; every pod
# writes into the same dataset directory on a shared ReadWriteMany volume. Shards are
# written atomically and skipped when present, so failed pods just retry (resume).
# After the job: `lgbnd simulate --out /data/train --episodes 1200 --manifest-only`
# (same options) rebuilds manifest.json from all shards (each pod also rebuilds it).
apiVersion: batch/v1
kind: Job
metadata:
  name: lgbnd-simulate-train
  labels: {app: lgbnd, component: simulate}
spec:
  completionMode: Indexed
  completions: 20          # = NUM_SHARDS
  parallelism: 20
  backoffLimitPerIndex: 3
  template:
    metadata:
      labels: {app: lgbnd, component: simulate}
    spec:
      restartPolicy: Never
      containers:
        - name: simulate
          image: ghcr.io/lgbnd/lgbnd:0.1.0   # an image with `pip install lgbnd[sim]`
          env:
            - name: NUM_SHARDS
              value: "20"
            - name: LGBND_DATA_DIR
              value: /data
            - name: OMP_NUM_THREADS
              value: "1"
          command: ["/bin/sh", "-c"]
          args:
            - >-
              exec lgbnd simulate --split train --episodes 1200 --workers 2
              --out /data/train --no-progress
              --shard-index "${JOB_COMPLETION_INDEX}" --num-shards "${NUM_SHARDS}"
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {cpu: "2", memory: 4Gi}
          volumeMounts:
            - {name: data, mountPath: /data}
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: lgbnd-data   # ReadWriteMany (NFS, CephFS, Filestore, EFS ...)
