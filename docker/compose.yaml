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
      # The Open Inference Protocol over gRPC beside HTTP (the balancer publishes both).
      TRFP_GRPC_PORT: 8001
      TRFP_GRPC_HOST: 0.0.0.0
      # Required: an empty key is refused by the service, and a deployment without one is open.
      TRFP_API_KEY: ${TRFP_API_KEY:?set TRFP_API_KEY to the key clients must send}
      # SIGTERM (compose stop, a rolling update): readiness fails at once, the replica serves
      # TRFP_DRAIN_DELAY_S more, then its ports close and work in flight has TRFP_DRAIN_TIMEOUT_S.
      TRFP_DRAIN_DELAY_S: ${TRFP_DRAIN_DELAY_S:-2}
      TRFP_DRAIN_TIMEOUT_S: ${TRFP_DRAIN_TIMEOUT_S:-10}
    volumes:
      # Models come from a volume: a new model folder needs no rebuild.
      - ${TRFP_MODELS:-../models}:/models:ro
    deploy:
      mode: replicated
      replicas: ${TRFP_REPLICAS:-2}
    # Least privilege: read-only root, no capabilities, no privilege gain, bounded resources.
    read_only: true
    tmpfs:
      - /tmp
    cap_drop:
      - ALL
    security_opt:
      - no-new-privileges:true
    mem_limit: ${TRFP_MEM_LIMIT:-1g}
    cpus: ${TRFP_CPUS:-1.0}
    pids_limit: 256
    healthcheck:
      # Ready, not only alive: a replica with no model loaded, or draining after SIGTERM, is
      # not healthy; two failed checks 5 s apart mark it so.
      test: ["CMD", "python3", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=2).status != 200)"]
      interval: 5s
      timeout: 2s
      retries: 2
      start_period: 20s
    # More than the drain delay and timeout together: a stopping replica is never killed mid-drain.
    stop_grace_period: 15s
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
      TRFP_GRPC_UPSTREAM: policy:8001
      # A replica that failed a try is skipped this long; a connect to a replica gives up after
      # this (docker/nginx.conf.template, docker/lb-entrypoint.sh).
      TRFP_LB_FAIL_TIMEOUT: ${TRFP_LB_FAIL_TIMEOUT:-5s}
      TRFP_LB_CONNECT_TIMEOUT: ${TRFP_LB_CONNECT_TIMEOUT:-500ms}
    ports:
      - "${TRFP_HOST:-127.0.0.1}:${TRFP_PORT:-8000}:80"
      - "${TRFP_HOST:-127.0.0.1}:${TRFP_GRPC_PUBLISH_PORT:-8001}:81"
    depends_on:
      policy:
        condition: service_healthy
    # nginx writes its config at start and switches to its worker user: only those rights.
    cap_drop:
      - ALL
    cap_add:
      - CHOWN
      - SETUID
      - SETGID
      - NET_BIND_SERVICE
      - DAC_OVERRIDE
    security_opt:
      - no-new-privileges:true
    mem_limit: 256m
    pids_limit: 128
    # nginx's graceful stop (SIGTERM is its fast one, dropping requests in flight).
    stop_signal: SIGQUIT
    restart: unless-stopped
