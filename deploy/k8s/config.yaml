# Shared settings of the API and the workers (LGBND_* environment variables).
apiVersion: v1
kind: ConfigMap
metadata:
  name: lgbnd-config
  labels: {app: lgbnd}
data:
  LGBND_QUEUE_BACKEND: redis
  LGBND_REDIS_PREFIX: lgbnd
  LGBND_MODELS_DIR: /app/models
  LGBND_SESSION_LOG_DIR: /var/lib/lgbnd/sessions
  LGBND_MAX_BATCH_SIZE: "64"
  LGBND_MAX_WAIT_MS: "5"
  LGBND_TORCH_THREADS: "1"
  OMP_NUM_THREADS: "1"
---
# Secrets: the Redis URL (with its password) and the API keys. Replace before applying, or
# create with: kubectl create secret generic lgbnd-secrets --from-literal=LGBND_REDIS_URL=... 
apiVersion: v1
kind: Secret
metadata:
  name: lgbnd-secrets
  labels: {app: lgbnd}
type: Opaque
stringData:
  LGBND_REDIS_URL: redis://:change-me@lgbnd-redis:6379/0
  LGBND_API_KEYS: change-me
  REDIS_PASSWORD: change-me
