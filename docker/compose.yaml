# docker compose -f docker/compose.yaml up
# One CAPE server with its healthcheck. Several replicas behind nginx: docker/compose.replicas.yaml (docs/deploy.md).
services:
  cape:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: cape:cpu
    ports:
      - "8000:8000"
    environment:
      CAPE_MAX_BATCH: "8"
      CAPE_MAX_WAIT_MS: "5"
      # CAPE_CHECKPOINT: /models/my_robot.safetensors
      # CAPE_CHECKPOINTS: pusht=/models/pusht.safetensors,arm=/models/arm.safetensors   # several models
      # CAPE_API_KEYS: change-me
    volumes:
      - ./models:/models:ro
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
      interval: 15s
      timeout: 5s
      start_period: 60s
      retries: 3
    restart: unless-stopped
