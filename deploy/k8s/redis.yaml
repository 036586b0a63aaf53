# Redis for the job streams. Nothing is kept on disk: a restarted Redis is empty, the API
# re-sends the jobs it is still waiting for, and the workers recreate their consumer groups.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: lgbnd-redis
  labels: {app: lgbnd, component: redis}
spec:
  replicas: 1
  selector:
    matchLabels: {app: lgbnd, component: redis}
  template:
    metadata:
      labels: {app: lgbnd, component: redis}
    spec:
      containers:
        - name: redis
          image: redis:7.2-alpine
          command: ["/bin/sh", "-c"]
          args:
            - exec redis-server --save "" --appendonly no --maxmemory 2gb --maxmemory-policy noeviction --requirepass "$REDIS_PASSWORD"
          env:
            - name: REDIS_PASSWORD
              valueFrom:
                secretKeyRef: {name: lgbnd-secrets, key: REDIS_PASSWORD}
          ports:
            - {name: redis, containerPort: 6379}
          readinessProbe:
            tcpSocket: {port: redis}
            periodSeconds: 5
          livenessProbe:
            tcpSocket: {port: redis}
            initialDelaySeconds: 10
            periodSeconds: 10
          resources:
            requests: {cpu: 500m, memory: 1Gi}
            limits: {memory: 3Gi}
---
apiVersion: v1
kind: Service
metadata:
  name: lgbnd-redis
  labels: {app: lgbnd, component: redis}
spec:
  selector: {app: lgbnd, component: redis}
  ports:
    - {name: redis, port: 6379, targetPort: redis}
