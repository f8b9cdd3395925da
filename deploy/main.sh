#!/usr/bin/env bash
# The main job: generate a drawer-open dataset and 1000 preferences, validate them, train
# MCP on them (reduced budget for a 2-core CPU: STEPS=20000, shortened pre-training), and
# evaluate every snapshot in Meta-World through the sim-bridge. Safe to run again: data
# generation is deterministic for a seed, and an existing run directory is resumed.
#   TASK=lever-pull EPISODES=200 PREFS=1000 SEED=0 STEPS=20000 deploy/main.sh
set -euo pipefail
source "$(dirname "$0")/env.sh"
"$MCP_ROOT/deploy/setup.sh"
cd "$MCP_ROOT"

TASK=${TASK:-drawer-open}
EPISODES=${EPISODES:-200}
PREFS=${PREFS:-1000}
SEED=${SEED:-0}
STEPS=${STEPS:-20000}
EVERY=${EVERY:-2000}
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

RUN=runs/main-$TASK-s$SEED
echo
echo "==> MCP learner: $STEPS steps into $RUN (paper defaults and Table 7 λ; reward 100 epochs, dynamics ≤ 10)"
resume=""; [ -f "$RUN/checkpoint.bin" ] && resume="--resume"
if [ -n "$resume" ]; then
    "$MCP_BIN" train --data "$DIR/dataset.npz" --prefs "$DIR/prefs-$PREFS.npz" --task "$TASK" \
        --run-dir "$RUN" --steps "$STEPS" --snapshot-every "$EVERY" --checkpoint-every "$EVERY" --resume
else
    "$MCP_BIN" train --data "$DIR/dataset.npz" --prefs "$DIR/prefs-$PREFS.npz" --task "$TASK" \
        --run-dir "$RUN" --seed "$SEED" --steps "$STEPS" --snapshot-every "$EVERY" --checkpoint-every "$EVERY" \
        --set reward.epochs=100 --set dynamics.max_epochs=10
fi
echo
echo "==> evaluating every snapshot (100 episodes each, authors' protocol)"
rm -f "$RUN/evals.jsonl"
"$MCP_BIN" eval --run-dir "$RUN" --episodes 100 --seed "$SEED"
echo
"$MCP_BIN" summarize --runs "$RUN" --data "$DIR/dataset.npz" --preferences "$PREFS"
