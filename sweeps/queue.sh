#!/usr/bin/env bash
# Run the trials of a queue file, JOBS at a time (default 2: one torch thread each on
# a 2-core machine), each with its log in runs/logs/. Every line is one resumable
# command, so running the same queue again continues unfinished trials and skips
# finished ones (training.train --resume; training.baselines --resume).
#
#   nohup sweeps/queue.sh sweeps/decoupled_prefix.queue > runs/logs/queue.log 2>&1 &
#
# PYTHON picks the interpreter (default .venv/bin/python).
set -euo pipefail
queue=${1:?usage: sweeps/queue.sh QUEUE_FILE [JOBS]}
jobs=${2:-2}
cd "$(dirname "$0")/.."
mkdir -p runs/logs
export PYTHON=${PYTHON:-.venv/bin/python}
grep -v '^\s*\(#\|$\)' "$queue" | xargs -P "$jobs" -I{} bash -c '
  cmd="$1"; name=$(sed -E "s/.*--out ([^ ]+).*/\1/" <<<"$cmd" | sed "s|^runs/||" | tr / _)
  echo "$(date -u +%FT%TZ) start $name"
  "$PYTHON" $cmd > "runs/logs/$name.log" 2>&1 && rc=0 || rc=$?
  if [ "$rc" -eq 0 ]; then
    echo "$(date -u +%FT%TZ) done  $name"
  else
    echo "$(date -u +%FT%TZ) FAIL  $name (exit $rc): $(tail -n 3 "runs/logs/$name.log" | tr "\n" " ")"
  fi' _ {}
