# Local stack: docker compose up --scale synth-worker=4
# One-shot training: docker compose --profile train run --rm train fit --shards /shards/demo ...
name: mocap-synth

x-synth-env: &synth-env
  SYNTH_REDIS_URL: redis://redis:6379/0
  SYNTH_DATA_ROOT: /data
  SYNTH_OUTPUT_ROOT: /shards

services:
  redis:
    image: redis:7-alpine
    # The image's entrypoint runs the server as its own unprivileged user (redis).
    command: ["redis-server", "--appendonly", "yes"]
    restart: unless-stopped
    volumes:
      - redis:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10

  synth-api:
    build:
      context: .
      dockerfile: services/synth/Dockerfile
    command: ["uvicorn", "services.synth.api:app", "--host", "0.0.0.0", "--port", "8001"]
    restart: unless-stopped
    environment:
      <<: *synth-env
      SYNTH_API_TOKEN: ${SYNTH_API_TOKEN:-}
    ports:
      - "8001:8001"
    volumes:
      - data:/data
      - shards:/shards
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8001/healthz', timeout=2)"]
      interval: 10s
      timeout: 3s
      retries: 5

  synth-worker:
    build:
      context: .
      dockerfile: services/synth/Dockerfile
    command: ["python", "-m", "services.synth.worker"]
    restart: unless-stopped
    environment:
      <<: *synth-env
      SYNTH_ALIVE_FILE: /var/lib/app/worker.alive
    volumes:
      - data:/data
      - shards:/shards
    depends_on:
      redis:
        condition: service_healthy
    # The worker touches SYNTH_ALIVE_FILE at each RQ heartbeat (idle: every SYNTH_MAINTENANCE_S).
    healthcheck:
      test: ["CMD", "python", "-m", "services.synth.worker", "--check-alive"]
      interval: 30s
      timeout: 10s
      start_period: 60s
      retries: 3
    deploy:
      replicas: 2

  train:
    profiles: ["train"]
    # A one-shot job (docker compose run): never restarted; its image's HEALTHCHECK covers a long fit.
    restart: "no"
    build:
      context: .
      dockerfile: services/train/Dockerfile
    environment:
      TRAIN_RUN_DIR: /models/runs/train
    volumes:
      - shards:/shards
      - models:/models

  infer:
    build:
      context: .
      dockerfile: services/infer/Dockerfile
    command: ["python", "-m", "services.infer", "--host", "0.0.0.0", "--port", "8000", "--no-access-log"]
    restart: unless-stopped
    environment:
      INFER_MODEL_DIR: ${INFER_MODEL_DIR:-/app/models/default}
      # Server processes (0: one per CPU core); each takes its share of the cores as onnxruntime
      # threads (services/infer/config.py).
      INFER_WORKERS: ${INFER_WORKERS:-0}
    ports:
      - "8000:8000"
    volumes:
      - models:/models
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=2)"]
      interval: 10s
      timeout: 3s
      retries: 5

volumes:
  redis:
  data:
  shards:
  models:
