#!/usr/bin/env bash
# Build the images, bring docker/compose.yaml up, check /act and gRPC ModelInfer through the
# load balancer reach both replicas, and tear everything down whatever happens.
#
#   docker/smoke.sh            run the smoke test (docker, else podman + podman-compose)
#   docker/smoke.sh --detect   print the engine that would be used; exit 1 if none is usable
#
# Engine detection and the images' build: docker/lib.sh (shared with docker/faults.sh).
set -euo pipefail
cd "$(dirname "$0")/.."

project=trfp-smoke
port=${SMOKE_PORT:-18080}
grpc_port=${SMOKE_GRPC_PORT:-18081}
python=${PYTHON:-.venv/bin/python}
requests=${SMOKE_REQUESTS:-40}

# shellcheck source=docker/lib.sh
. docker/lib.sh

if [ "${1:-}" = "--detect" ]; then
  detect
  exit $?
fi

engine=$(detect) || { echo "smoke: no usable Docker engine or podman + podman-compose" >&2; exit 1; }
# compose requires a key (an open deployment is refused); the smoke test makes one up.
export TRFP_API_KEY=${TRFP_API_KEY:-smoke-$RANDOM$RANDOM$RANDOM}
set_compose "$engine" "$project"

cleanup() {
  echo "smoke: tearing down"
  TRFP_PORT=$port TRFP_GRPC_PUBLISH_PORT=$grpc_port "${compose[@]}" down -t 2 >/dev/null 2>&1 || true
}
trap cleanup EXIT

build_images "$engine" smoke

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
