#!/usr/bin/env bash
# The main job. For now (foundation issue): generate a drawer-open dataset and 1000
# preferences, validate both and print their statistics. Safe to run again: generation is
# deterministic for a seed, so a rerun rewrites identical data.
#   TASK=lever-pull EPISODES=200 PREFS=1000 SEED=0 deploy/main.sh
set -euo pipefail
source "$(dirname "$0")/env.sh"
"$MCP_ROOT/deploy/setup.sh"
cd "$MCP_ROOT"

TASK=${TASK:-drawer-open}
EPISODES=${EPISODES:-200}
PREFS=${PREFS:-1000}
SEED=${SEED:-0}
DIR=data/$TASK
mkdir -p "$DIR"

echo "==> dataset: $TASK, $EPISODES episodes, seed $SEED"
"$MCP_BIN" gen-data --task "$TASK" --episodes "$EPISODES" --seed "$SEED" --out "$DIR/dataset.npz"
echo
echo "==> $PREFS preferences"
"$MCP_BIN" gen-prefs --data "$DIR/dataset.npz" -n "$PREFS" --seed "$SEED" --out "$DIR/prefs-$PREFS.npz"
echo
echo "==> validated files"
"$MCP_BIN" inspect --data "$DIR/dataset.npz" --prefs "$DIR/prefs-$PREFS.npz" \
    --results "docs/results/dataset-$TASK.json"
