# The policy service: serving install only (no torch, no compiler), shipped models, non-root.
#   docker build -f docker/Dockerfile -t trfp-service .
ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY model_format model_format
COPY service service
COPY training training
COPY clients clients
COPY envs envs
COPY protocol protocol
RUN python3 -m venv /opt/venv \
 && /opt/venv/bin/pip install --no-cache-dir --upgrade pip \
 && /opt/venv/bin/pip install --no-cache-dir '.[serve]' \
 && /opt/venv/bin/python -c "import service.app" \
 && ! /opt/venv/bin/python -c "import torch" 2>/dev/null \
 && /opt/venv/bin/pip uninstall -q -y pip setuptools

FROM ${BASE_IMAGE}
RUN useradd --system --uid 10001 --no-create-home --shell /usr/sbin/nologin trfp
COPY --from=build /opt/venv /opt/venv
COPY models /models
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    TRFP_MODEL_DIR=/models
USER trfp
EXPOSE 8000 8001
HEALTHCHECK --interval=5s --timeout=2s --start-period=20s --retries=2 \
  CMD ["python3", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=2).status != 200)"]
# Idle keep-alive connections close after 5 s; at most 512 connections at once (503 past it).
CMD ["uvicorn", "service.app:app", "--host", "0.0.0.0", "--port", "8000", "--no-access-log", "--timeout-keep-alive", "5", "--limit-concurrency", "512"]
