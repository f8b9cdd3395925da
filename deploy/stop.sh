#!/usr/bin/env bash
# Stops every node `deploy/launch.sh` started for a sweep: SIGTERM (clean shutdown), then
# SIGKILL for whatever is left after 10 s.   deploy/stop.sh sweeps/<id>
set -uo pipefail
DIR=${1:?usage: deploy/stop.sh sweeps/<id>}
shopt -s nullglob
pids=()
for f in "$DIR"/nodes/*.pid; do pids+=("$(cat "$f")"); done
[ ${#pids[@]} -eq 0 ] && { echo "no nodes recorded in $DIR/nodes"; exit 0; }
for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null; done
for _ in $(seq 100); do
    alive=0
    for p in "${pids[@]}"; do kill -0 "$p" 2>/dev/null && alive=1; done
    [ $alive = 0 ] && break
    sleep 0.1
done
for p in "${pids[@]}"; do kill -KILL "$p" 2>/dev/null; done
rm -f "$DIR"/nodes/*.pid
echo "stopped ${#pids[@]} nodes of $DIR"
