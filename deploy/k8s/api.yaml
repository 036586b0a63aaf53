# The HTTP API: validates, enqueues predict jobs on Redis Streams, logs sessions to MCAP.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: lgbnd-api
  labels: {app: lgbnd, component: api}
spec:
  replicas: 2
  selector:
    matchLabels: {app: lgbnd, component: api}
  template:
    metadata:
      labels: {app: lgbnd, component: api}
    spec:
      terminationGracePeriodSeconds: 30
      securityContext: {runAsNonRoot: true, runAsUser: 10001, fsGroup: 10001}
      containers:
        - name: api
          image: ghcr.io/lgbnd/lgbnd:0.1.0
          command: ["lgbnd", "serve", "--host", "0.0.0.0", "--port", "8000"]
          ports:
            - {name: http, containerPort: 8000}
          envFrom:
            - configMapRef: {name: lgbnd-config}
            - secretRef: {name: lgbnd-secrets}
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            initialDelaySeconds: 60   # room for a first start to compile the CPU kernels (deploy/Dockerfile)
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests: {cpu: "1", memory: 2Gi}
            limits: {cpu: "2", memory: 4Gi}
          volumeMounts:
            - {name: sessions, mountPath: /var/lib/lgbnd/sessions}
      volumes:
        - name: sessions
          persistentVolumeClaim:
            claimName: lgbnd-sessions
---
apiVersion: v1
kind: Service
metadata:
  name: lgbnd-api
  labels: {app: lgbnd, component: api}
spec:
  type: ClusterIP
  selector: {app: lgbnd, component: api}
  ports:
    - {name: http, port: 80, targetPort: http}
---
# MCAP session logs of all API pods (ReadWriteMany: NFS, CephFS, EFS, Filestore ...)
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: lgbnd-sessions
  labels: {app: lgbnd}
spec:
  accessModes: [ReadWriteMany]
  resources:
    requests: {storage: 50Gi}
