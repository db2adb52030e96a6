#!/usr/bin/env bash
# Build the images, bring docker/compose.yaml up, check /act and gRPC ModelInfer through the
# load balancer reach both replicas, and tear everything down whatever happens.
#
#   docker/smoke.sh            run the smoke test (docker, else podman + podman-compose)
#   docker/smoke.sh --detect   print the engine that would be used; exit 1 if none is usable
#
# With podman and no BASE_IMAGE given, the base image is built from Debian's packages
# with debootstrap (no Docker Hub needed) as localhost/debian-py:bookworm.
set -euo pipefail
cd "$(dirname "$0")/.."

project=trfp-smoke
port=${SMOKE_PORT:-18080}
grpc_port=${SMOKE_GRPC_PORT:-18081}
python=${PYTHON:-.venv/bin/python}
requests=${SMOKE_REQUESTS:-40}

detect() {
  if command -v docker >/dev/null 2>&1 && docker info >/dev/null 2>&1 && docker compose version >/dev/null 2>&1; then
    echo docker
  elif command -v podman >/dev/null 2>&1 && podman info >/dev/null 2>&1 && compose_cmd >/dev/null 2>&1; then
    echo podman
  else
    return 1
  fi
}

compose_cmd() {
  if command -v podman-compose >/dev/null 2>&1; then command -v podman-compose
  elif [ -x .venv/bin/podman-compose ]; then echo .venv/bin/podman-compose
  else return 1
  fi
}

if [ "${1:-}" = "--detect" ]; then
  detect
  exit $?
fi

engine=$(detect) || { echo "smoke: no usable Docker engine or podman + podman-compose" >&2; exit 1; }
# compose requires a key (an open deployment is refused); the smoke test makes one up.
export TRFP_API_KEY=${TRFP_API_KEY:-smoke-$RANDOM$RANDOM$RANDOM}
if [ "$engine" = docker ]; then
  compose=(docker compose)
else
  compose=("$(compose_cmd)")
fi
compose+=(-f docker/compose.yaml -p "$project")

cleanup() {
  echo "smoke: tearing down"
  TRFP_PORT=$port TRFP_GRPC_PUBLISH_PORT=$grpc_port "${compose[@]}" down -t 2 >/dev/null 2>&1 || true
}
trap cleanup EXIT

if [ "$engine" = podman ]; then
  base=${BASE_IMAGE:-localhost/debian-py:bookworm}
  if [ -z "${BASE_IMAGE:-}" ] && ! podman image exists "$base"; then
    command -v debootstrap >/dev/null || { echo "smoke: need debootstrap to build $base" >&2; exit 1; }
    mirror=$(awk '/^URIs:/ { print $2; exit } /^deb / { print $2; exit }' /etc/apt/sources.list.d/* /etc/apt/sources.list 2>/dev/null || true)
    rootfs=$(mktemp -d)
    echo "smoke: building $base with debootstrap from ${mirror:-http://deb.debian.org/debian}"
    debootstrap --variant=minbase --include=python3,python3-venv,python3-pip,ca-certificates \
      bookworm "$rootfs" "${mirror:-http://deb.debian.org/debian}" >/dev/null
    # Package caches, docs and locales are of no use in an image.
    rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/* \
      "$rootfs"/usr/share/doc "$rootfs"/usr/share/man "$rootfs"/usr/share/locale
    tar -C "$rootfs" -c . | podman import - "$base" >/dev/null 2>&1
    rm -rf "$rootfs"
  fi
  # pip and apt inside the build reach their registries through the host's network and CA bundle.
  ca=/etc/ssl/certs/ca-certificates.crt
  build=(podman build -q --format docker --network=host -v "$ca:$ca:ro" --build-arg "BASE_IMAGE=$base")
  echo "smoke: building images with podman on $base"
  "${build[@]}" -f docker/Dockerfile -t localhost/trfp-service:latest . >/dev/null
  "${build[@]}" -f docker/Dockerfile.lb -t localhost/trfp-lb:latest . >/dev/null
else
  echo "smoke: building images with docker"
  "${compose[@]}" build -q
fi

size=$("$engine" image inspect localhost/trfp-service:latest --format '{{.Size}}')
echo "smoke: runtime image localhost/trfp-service:latest is $((size / 1000000)) MB"

echo "smoke: starting 2 replicas and the load balancer on 127.0.0.1:$port"
TRFP_PORT=$port TRFP_GRPC_PUBLISH_PORT=$grpc_port "${compose[@]}" up -d >/dev/null

url=http://127.0.0.1:$port
deadline=$((SECONDS + 180))
until curl -fsS "$url/readyz" >/dev/null 2>&1; do
  if [ $SECONDS -gt $deadline ]; then
    echo "smoke: FAIL: the service did not become ready through the load balancer" >&2
    TRFP_PORT=$port TRFP_GRPC_PUBLISH_PORT=$grpc_port "${compose[@]}" logs 2>&1 | tail -40 >&2
    exit 1
  fi
  sleep 1
done

instances=()
for i in $(seq 1 "$requests"); do
  headers=$(curl -fsS -D - -o /tmp/trfp-smoke-body.json -H 'content-type: application/json' -H "x-api-key: $TRFP_API_KEY" \
    -d '{"model": "InvertedPendulum-v5", "observation": [0, 0.1, 0, -0.1], "steps": 1, "seed": '"$i"'}' "$url/act")
  grep -q '"action"' /tmp/trfp-smoke-body.json || { echo "smoke: FAIL: /act answered $(cat /tmp/trfp-smoke-body.json)" >&2; exit 1; }
  instances+=("$(printf '%s\n' "$headers" | tr -d '\r' | awk -F': ' 'tolower($1) == "x-trfp-instance" { print $2 }')")
done
distinct=$(printf '%s\n' "${instances[@]}" | sort -u | grep -c .)
echo "smoke: $requests /act requests answered by $distinct replicas: $(printf '%s\n' "${instances[@]}" | sort | uniq -c | tr -s ' ' | tr '\n' ';')"
if [ "$distinct" -lt 2 ]; then
  echo "smoke: FAIL: expected both replicas to answer" >&2
  exit 1
fi
unkeyed=$(curl -s -o /dev/null -w '%{http_code}' -H 'content-type: application/json' -d '{"observation": [0, 0, 0, 0]}' "$url/act")
if [ "$unkeyed" != 401 ]; then
  echo "smoke: FAIL: /act without the key answered $unkeyed, not 401" >&2
  exit 1
fi
"$python" docker/smoke_grpc.py "127.0.0.1:$grpc_port" "$TRFP_API_KEY" "$requests"
echo "smoke: PASS"
