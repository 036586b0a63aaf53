# API + Redis + N model workers on one host:
#   docker compose -f deploy/compose.yaml up --build --scale worker=3
# The API enqueues predict jobs on Redis Streams; each worker holds the models and runs batches.
# With a GPU (NVIDIA driver + container toolkit), the profile "gpu" adds a CUDA worker instead of the CPU ones:
#   docker compose -f deploy/compose.yaml --profile gpu up --build --scale worker=0
name: lgbnd
x-lgbnd-env: &lgbnd-env
  LGBND_QUEUE_BACKEND: redis
  LGBND_REDIS_URL: redis://redis:6379/0
  LGBND_REDIS_PREFIX: lgbnd
  LGBND_MODELS_DIR: /app/models
  LGBND_TORCH_THREADS: "1"
  OMP_NUM_THREADS: "1"

services:
  redis:
    image: redis:7.2-alpine
    command: ["redis-server", "--save", "", "--appendonly", "no", "--maxmemory-policy", "noeviction"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 2s
      retries: 10

  api:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
      args:
        BASE_IMAGE: ${LGBND_BASE_IMAGE:-python:3.11-slim}
    image: lgbnd:0.1.0
    environment:
      <<: *lgbnd-env
      LGBND_SESSION_LOG_DIR: /var/lib/lgbnd/sessions
    ports: ["8000:8000"]
    volumes:
      - sessions:/var/lib/lgbnd/sessions
    depends_on:
      redis: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2)"]
      interval: 10s
      timeout: 3s
      retries: 5
    stop_grace_period: 20s   # finish the session logs on SIGTERM

  worker:
    image: lgbnd:0.1.0
    command: ["lgbnd", "worker", "--redis", "redis://redis:6379/0", "--models-dir", "/app/models", "--claim-idle-s", "10",
              "--device", "cpu"]
    environment: *lgbnd-env
    depends_on:
      redis: {condition: service_healthy}
      api: {condition: service_started}   # builds the image
    deploy:
      replicas: ${LGBND_WORKERS:-2}
    stop_grace_period: 30s   # the batch in progress finishes and is acknowledged

  # Started only with --profile gpu, so hosts without GPUs (and `docker compose config`) never need one.
  # The image's torch comes from a CUDA wheel index (the base image does not make torch a CUDA build); the
  # worker refuses to start in one line where CUDA is not usable (--device cuda never falls back to the CPU).
  # Docker reserves the same first GPU for every replica: for one worker per GPU, copy this service per GPU
  # with device_ids: ["1"], ... instead of count.
  worker-gpu:
    profiles: ["gpu"]
    build:
      context: ..
      dockerfile: deploy/Dockerfile
      args:
        TORCH_INDEX_URL: ${LGBND_TORCH_INDEX_URL:-https://download.pytorch.org/whl/cu126}
    image: lgbnd:0.1.0-cuda
    command: ["lgbnd", "worker", "--redis", "redis://redis:6379/0", "--models-dir", "/app/models", "--claim-idle-s", "10",
              "--device", "cuda"]
    environment: *lgbnd-env
    depends_on:
      redis: {condition: service_healthy}
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    stop_grace_period: 30s

volumes:
  sessions:
