#!/usr/bin/env bash
# Stops every node `deploy/launch.sh` started for a sweep: SIGTERM (clean shutdown), then
# SIGKILL for whatever is left after 10 s.   deploy/stop.sh sweeps/<id>
# The coordinator goes first, so that it does not journal the workers' departure as a lost
# attempt: the resumed sweep releases the leases its stop cut off at no cost.
set -uo pipefail
DIR=${1:?usage: deploy/stop.sh sweeps/<id>}
shopt -s nullglob
files=("$DIR"/nodes/*.pid)
[ ${#files[@]} -eq 0 ] && { echo "no nodes recorded in $DIR/nodes"; exit 0; }
# SIGTERM to the given pids, SIGKILL to those still alive after 10 s.
stop() {
    for p in "$@"; do kill -TERM "$p" 2>/dev/null; done
    for _ in $(seq 100); do
        alive=0
        for p in "$@"; do kill -0 "$p" 2>/dev/null && alive=1; done
        [ $alive = 0 ] && break
        sleep 0.1
    done
    for p in "$@"; do kill -KILL "$p" 2>/dev/null; done
}
first=(); rest=()
for f in "${files[@]}"; do
    case $(basename "$f") in
        coordinator.pid) first+=("$(cat "$f")") ;;
        *) rest+=("$(cat "$f")") ;;
    esac
done
[ ${#first[@]} -gt 0 ] && stop "${first[@]}"
[ ${#rest[@]} -gt 0 ] && stop "${rest[@]}"
rm -f "$DIR"/nodes/*.pid
echo "stopped ${#files[@]} nodes of $DIR"
