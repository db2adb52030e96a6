# docker compose -f docker/compose.yaml up      (or podman-compose; see docker/smoke.sh)
name: trfp

services:
  policy:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      args:
        BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim}
    image: localhost/trfp-service:latest
    environment:
      TRFP_MODEL_DIR: /models
      TRFP_DEFAULT_MODEL: ${TRFP_DEFAULT_MODEL:-Walker2d-v5}
      TRFP_ORT_THREADS: ${TRFP_ORT_THREADS:-1}
      # One thread per replica: the replicas already share the cores.
      TRFP_ORT_WIDE_THREADS: ${TRFP_ORT_WIDE_THREADS:-1}
      TRFP_MAX_BATCH: ${TRFP_MAX_BATCH:-1024}
      TRFP_API_KEY: ${TRFP_API_KEY:-}
    volumes:
      # Models come from a volume: a new model folder needs no rebuild.
      - ${TRFP_MODELS:-../models}:/models:ro
    deploy:
      mode: replicated
      replicas: ${TRFP_REPLICAS:-2}
    healthcheck:
      test: ["CMD", "python3", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2).status != 200)"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 20s
    restart: unless-stopped

  lb:
    build:
      context: ..
      dockerfile: docker/Dockerfile.lb
      args:
        BASE_IMAGE: ${LB_BASE_IMAGE:-debian:bookworm-slim}
    image: localhost/trfp-lb:latest
    environment:
      TRFP_UPSTREAM: policy:8000
    ports:
      - "${TRFP_HOST:-127.0.0.1}:${TRFP_PORT:-8000}:80"
    depends_on:
      policy:
        condition: service_healthy
    restart: unless-stopped
