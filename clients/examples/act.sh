#!/usr/bin/env bash
# Post one observation to the policy service with curl and print the reply.
#   clients/examples/act.sh [URL] [MODEL] [OBSERVATION-JSON]
#   clients/examples/act.sh http://127.0.0.1:8000 InvertedPendulum-v5 '[0.0, 0.1, 0.0, -0.1]'
set -euo pipefail
url=${1:-http://127.0.0.1:8000}
model=${2:-InvertedPendulum-v5}
observation=${3:-[0.0, 0.1, 0.0, -0.1]}
auth=()
if [ -n "${TRFP_API_KEY:-}" ]; then auth=(-H "X-API-Key: ${TRFP_API_KEY}"); fi
curl --silent --show-error --fail-with-body "${auth[@]}" \
  -H 'Content-Type: application/json' \
  -d "{\"model\": \"${model}\", \"observation\": ${observation}, \"steps\": 1, \"candidates\": 4}" \
  "${url}/act"
echo
