#!/usr/bin/env bash
# Faults under load, and no request lost. Builds the images (as docker/smoke.sh), then:
#
# 1. two replicas behind the balancer (docker/compose.yaml); 16 clients (8 HTTP /act, 8 gRPC
#    ModelInfer) for FAULTS_SECONDS (60) s while one replica is SIGKILLed and restarted at
#    1/4 of the run, POST /models/reload reaches each replica after its model folder changed
#    at 1/2, and a replica is stopped with SIGTERM at 3/4;
# 2. one replica alone, no balancer: readiness-gated clients (and two clients of the
#    heaviest allowed request) while it gets SIGTERM: every request it accepted is answered.
#
# Prints, per phase, requests sent, answered and failed by kind and p50/p99/max latency
# (docker/faults_load.py); exits 1 if any request failed, and tears everything down
# whatever happens.
#
#   docker/faults.sh     FAULTS_SECONDS=60 FAULTS_HTTP_CLIENTS=8 FAULTS_GRPC_CLIENTS=8
#                        FAULTS_RATE=10 (requests a second per client) FAULTS_OUT=DIR (reports)
#                        FAULTS_RETRIES=3 (the clients' retries, as RemotePolicy's; 0: the balancer alone)
set -euo pipefail
cd "$(dirname "$0")/.."

project=trfp-faults
port=${FAULTS_PORT:-18180}
grpc_port=${FAULTS_GRPC_PORT:-18181}
solo_port=${FAULTS_SOLO_PORT:-18190}
solo_grpc_port=${FAULTS_SOLO_GRPC_PORT:-18191}
seconds=${FAULTS_SECONDS:-60}
python=${PYTHON:-.venv/bin/python}
model=InvertedPendulum-v5
solo=trfp-faults-solo
load=(docker/faults_load.py --model "$model" --rate "${FAULTS_RATE:-10}" --retries "${FAULTS_RETRIES:-3}")

# shellcheck source=docker/lib.sh
. docker/lib.sh

engine=$(detect) || { echo "faults: no usable Docker engine or podman + podman-compose" >&2; exit 1; }
export TRFP_API_KEY=${TRFP_API_KEY:-faults-$RANDOM$RANDOM$RANDOM}
set_compose "$engine" "$project"
work=$(mktemp -d)
out=${FAULTS_OUT:-$work/out}
mkdir -p "$out"
# The replicas serve a copy of the model, so that the reload phase can change it.
models=$work/models
mkdir -p "$models"
cp -r "models/$model" "$models/"
chmod -R a+rX "$work"
export TRFP_MODELS=$models TRFP_DEFAULT_MODEL=$model TRFP_PORT=$port TRFP_GRPC_PUBLISH_PORT=$grpc_port

cleanup() {
  echo "faults: tearing down"
  "${compose[@]}" down -t 2 >/dev/null 2>&1 || true
  "$engine" rm -f "$solo" >/dev/null 2>&1 || true
  rm -rf "$models" "$work/events"*
  [ -n "${FAULTS_OUT:-}" ] || rm -rf "$work"
}
trap cleanup EXIT

now() { date +%s.%N; }
event() { echo "$(now) $1" >> "$2"; echo "faults: $(date +%T) $1"; }
# Sleep until $1 seconds after the load's start (its "start" line in the events file $2).
at() {
  local start
  start=$(awk '$2 == "start" { print $1; exit }' "$2")
  sleep "$(awk -v s="$start" -v d="$1" -v n="$(now)" 'BEGIN { t = s + d - n; print (t > 0 ? t : 0) }')"
}
wait_for_start() {
  local deadline=$((SECONDS + 60))
  until grep -q ' start$' "$1" 2>/dev/null; do
    [ $SECONDS -lt $deadline ] || { echo "faults: FAIL: the load never started" >&2; exit 1; }
    sleep 0.1
  done
}
# The replicas' container ids, in a stable order.
replicas() {
  "$engine" ps -q --filter "label=com.docker.compose.project=$project" \
    --filter "label=com.docker.compose.service=policy" | sort
}
# Seconds until container $1 has exited (it was signalled at $2).
exited_after() {
  "$engine" wait "$1" >/dev/null 2>>"$out/engine.log" || true
  awk -v a="$2" -v b="$(now)" 'BEGIN { printf "%.1f", b - a }'
}
# Run an engine command, its chatter (podman without systemd warns about healthchecks) in
# $out/engine.log, shown if it fails.
quiet() {
  "$@" >/dev/null 2>>"$out/engine.log" || { echo "faults: FAIL: $*" >&2; tail -20 "$out/engine.log" >&2; return 1; }
}
# POST /models/reload inside container $1 (the replica's own port: every replica must reload).
reload() {
  "$engine" exec "$1" python3 -c 'import json, os, urllib.request as u
r = u.Request("http://127.0.0.1:8000/models/reload", method="POST", headers={"x-api-key": os.environ["TRFP_API_KEY"]})
body = json.load(u.urlopen(r, timeout=60))
print([m["name"] for m in body["models"]], "refused:", body["refused"] or "none")'
}

build_images "$engine" faults

# -- 1. Two replicas behind the balancer.
echo "faults: starting 2 replicas and the balancer on 127.0.0.1:$port (gRPC $grpc_port)"
quiet "${compose[@]}" up -d
deadline=$((SECONDS + 180))
until [ "$(replicas | wc -l)" -eq 2 ] && [ "$(for _ in 1 2 3 4 5 6; do
  curl -fsS -o /dev/null -D - "http://127.0.0.1:$port/readyz" 2>/dev/null | tr -d '\r' |
    awk -F': ' 'tolower($1) == "x-trfp-instance" { print $2 }'
done | sort -u | wc -l)" -eq 2 ]; do
  if [ $SECONDS -gt $deadline ]; then
    echo "faults: FAIL: two replicas did not become ready behind the balancer" >&2
    "${compose[@]}" logs 2>&1 | tail -40 >&2
    exit 1
  fi
  sleep 1
done
read -r -a ids <<< "$(replicas | tr '\n' ' ')"
events=$work/events
: > "$events"
"$python" "${load[@]}" --http "http://127.0.0.1:$port" --grpc "127.0.0.1:$grpc_port" --key "$TRFP_API_KEY" \
  --seconds "$seconds" --http-clients "${FAULTS_HTTP_CLIENTS:-8}" --grpc-clients "${FAULTS_GRPC_CLIENTS:-8}" \
  --events "$events" --json "$out/balanced.json" --records "$out/balanced.csv" > "$out/balanced.txt" 2>&1 &
load_pid=$!
wait_for_start "$events"

at "$(awk -v s="$seconds" 'BEGIN { print s / 4 }')" "$events"
event kill "$events"
quiet "$engine" kill -s KILL "${ids[0]}"
quiet "$engine" start "${ids[0]}"  # what a restart policy does after a crash
echo "faults: $(date +%T) restarted ${ids[0]:0:12}"

at "$(awk -v s="$seconds" 'BEGIN { print s / 2 }')" "$events"
event reload "$events"
# A changed model folder: a new card (the graphs unchanged, so every answer must stay the
# same), written whole before the rename, as a deployment would.
card=$models/$model/model.json
"$python" -c 'import json, sys; c = json.load(open(sys.argv[1])); c["training"]["wall_time_s"] += 1; print(json.dumps(c))' \
  "$card" > "$card.new" && chmod a+r "$card.new" && mv "$card.new" "$card"
for id in "${ids[@]}"; do echo "faults: reload ${id:0:12}: $(reload "$id")"; done

at "$(awk -v s="$seconds" 'BEGIN { print s * 3 / 4 }')" "$events"
event sigterm "$events"
signalled=$(now)
quiet "$engine" stop -t 20 "${ids[1]}" &
echo "faults: ${ids[1]:0:12} exited $(exited_after "${ids[1]}" "$signalled") s after SIGTERM"

rc=0
wait "$load_pid" || rc=$?
echo "faults: two replicas behind the balancer, $seconds s:"
cat "$out/balanced.txt"
lb=$("$engine" ps -q --filter "label=com.docker.compose.project=$project" --filter "label=com.docker.compose.service=lb")
"$engine" logs "$lb" > "$out/lb.log" 2>&1 || true
grep '^lb: ' "$out/lb.log" | sed 's/^/faults: balancer: /' || true
tries=$(grep '"POST ' "$out/lb.log" | grep 'upstream=[^ ]*, ' || true)
echo "faults: balancer: $(printf '%s' "$tries" | grep -c . || true) requests of the load sent to a second replica" \
  "after the first failed; by the tries' statuses: $(printf '%s\n' "$tries" | grep -o 'upstream_status=.*' |
    sort | uniq -c | awk '{ $1 = $1; printf "%s; ", $0 }')"
"${compose[@]}" down -t 2 >/dev/null 2>&1 || true

# -- 2. One replica alone, SIGTERM mid-load.
echo "faults: one replica alone on 127.0.0.1:$solo_port (gRPC $solo_grpc_port), SIGTERM mid-load"
quiet "$engine" run -d --name "$solo" -p "127.0.0.1:$solo_port:8000" -p "127.0.0.1:$solo_grpc_port:8001" \
  -e TRFP_API_KEY -e TRFP_DEFAULT_MODEL="$model" -e TRFP_GRPC_PORT=8001 -e TRFP_GRPC_HOST=0.0.0.0 \
  -e TRFP_ORT_WIDE_THREADS=1 -e TRFP_DRAIN_DELAY_S=1 -e TRFP_DRAIN_TIMEOUT_S=30 \
  -v "$models:/models:ro" -e TRFP_MODEL_DIR=/models --cpus 1 --read-only --tmpfs /tmp \
  localhost/trfp-service:latest
deadline=$((SECONDS + 120))
until curl -fsS -o /dev/null "http://127.0.0.1:$solo_port/readyz" 2>/dev/null; do
  [ $SECONDS -lt $deadline ] || { echo "faults: FAIL: the lone replica did not become ready" >&2; exit 1; }
  sleep 1
done
solo_events=$work/events-solo
: > "$solo_events"
"$python" "${load[@]}" --http "http://127.0.0.1:$solo_port" --grpc "127.0.0.1:$solo_grpc_port" \
  --key "$TRFP_API_KEY" --seconds 60 --http-clients 7 --grpc-clients 7 --heavy-clients 2 --readiness \
  --events "$solo_events" --json "$out/solo.json" --records "$out/solo.csv" > "$out/solo.txt" 2>&1 &
load_pid=$!
wait_for_start "$solo_events"
at 10 "$solo_events"
event sigterm "$solo_events"
signalled=$(now)
quiet "$engine" stop -t 40 "$solo" &
echo "faults: the lone replica exited $(exited_after "$solo" "$signalled") s after SIGTERM"
solo_rc=0
wait "$load_pid" || solo_rc=$?
echo "faults: one replica alone, SIGTERM at 10 s:"
cat "$out/solo.txt"

if [ "$rc" -ne 0 ] || [ "$solo_rc" -ne 0 ]; then
  echo "faults: FAIL: requests failed (see above)" >&2
  exit 1
fi
echo "faults: PASS: no request failed"
