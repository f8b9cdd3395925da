#!/usr/bin/env bash
# The issue-3 experiment: MCP on drawer-open (generated data, 1000 preferences), 3 seeds,
# reduced budget for a 2-core CPU (see docs/RESULTS.md), each snapshot evaluated locally
# through the sim-bridge; writes docs/results/mcp-drawer-open.json.
#   STEPS=20000 EVERY=2000 SEEDS="0 1 2" deploy/mcp-drawer-open.sh
set -euo pipefail
source "$(dirname "$0")/env.sh"
cd "$MCP_ROOT"
STEPS=${STEPS:-20000}
SEEDS=${SEEDS:-"0 1 2"}
EVERY=${EVERY:-2000}
DATA=data/drawer-open/dataset.npz
PREFS=data/drawer-open/prefs-1000.npz
[ -f "$DATA" ] && [ -f "$PREFS" ] || { echo "no drawer-open data: run deploy/main.sh first" >&2; exit 1; }
for seed in $SEEDS; do
    dir=runs/mcp-drawer-open-s$seed
    resume=""; [ -f "$dir/checkpoint.bin" ] && resume="--resume"
    "$MCP_BIN" train --data "$DATA" --prefs "$PREFS" --task drawer-open --run-dir "$dir" \
        --seed "$seed" --steps "$STEPS" --snapshot-every "$EVERY" --checkpoint-every "$EVERY" \
        --set reward.epochs="${REWARD_EPOCHS:-100}" --set dynamics.max_epochs="${DYN_EPOCHS:-10}" $resume
    rm -f "$dir/evals.jsonl"
    "$MCP_BIN" eval --run-dir "$dir" --episodes "${EPISODES:-100}" --seed "$seed"
done
"$MCP_BIN" summarize --runs runs/mcp-drawer-open-s* --data "$DATA" --preferences 1000 \
    --out docs/results/mcp-drawer-open.json
