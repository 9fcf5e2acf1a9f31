# Several CAPE replicas behind nginx. The server is stateless (an MPC client sends its warm start with every
# /v1/plan), so any replica can answer any request and a plain round-robin balancer is enough.
#
#   docker compose -f docker/compose.replicas.yaml up --build
#   curl -sS http://127.0.0.1:8000/readyz
#
# Each replica batches concurrent requests on its own CPU/GPU; give each one its own cores (CAPE_THREADS) so
# replicas do not fight over them. A replica whose queue is full answers 503: nginx retries the request on
# the next replica (proxy_next_upstream), and cape-client retries with backoff on what still comes back 503.
services:
  cape:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: cape:cpu
    environment:
      CAPE_MAX_BATCH: "8"
      CAPE_MAX_WAIT_MS: "5"
      CAPE_THREADS: "2"
      # CAPE_CHECKPOINT: /models/my_robot.safetensors
      # CAPE_API_KEYS: change-me
    volumes:
      - ./models:/models:ro
    deploy:
      replicas: 3
      resources:
        limits:
          cpus: "2"
          memory: 4g
    healthcheck:
      # Healthy = ready (/readyz: model loaded and warmed), so the balancer starts only once replicas can plan.
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4)"]
      interval: 15s
      timeout: 5s
      start_period: 60s
      retries: 3
    restart: unless-stopped

  lb:
    image: nginx:1.27-alpine
    ports:
      - "8000:8000"
    configs:
      - source: nginx_conf
        target: /etc/nginx/conf.d/default.conf
    depends_on:
      cape:
        condition: service_healthy
    restart: unless-stopped

configs:
  nginx_conf:
    content: |
      # Docker's DNS returns every replica's address for `cape`; nginx resolves it at start and balances
      # across all of them (after scaling up or down, `docker compose restart lb` picks up the new set).
      map $http_x_request_id $cape_request_id {   # keep the client's request id, else nginx's own
        default $http_x_request_id;
        ""      $request_id;
      }
      upstream cape_replicas {
        server cape:8000 max_fails=3 fail_timeout=10s;
        keepalive 32;
      }
      server {
        listen 8000;
        client_max_body_size 32m;                # the server's own CAPE_MAX_BODY_BYTES decides; keep this >= it
        location / {
          proxy_pass http://cape_replicas;
          proxy_http_version 1.1;
          proxy_set_header Connection "";
          proxy_set_header X-Request-ID $cape_request_id;
          proxy_read_timeout 60s;                # >= CAPE_REQUEST_TIMEOUT_S
          # Every endpoint is free of side effects, so a refused or overloaded attempt can go to another replica.
          proxy_next_upstream error timeout http_503;
          proxy_next_upstream_tries 3;
        }
      }
