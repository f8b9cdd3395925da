#!/usr/bin/env bash
# The main job, through the real distributed pipeline on one machine:
#   data + 1000 preferences → router → recorder + two evaluator nodes + MCP learner
#   → live table (mcp watch) → the run's score and its learning-curve plot.
# Defaults are a reduced budget for a 2-core CPU (~11 min after the build): 15 000 MCP steps,
# reward MLE 100 epochs, dynamics MLE ≤ 10 epochs, an evaluation of 50 episodes every 1 500
# steps. `--paper` uses the paper's settings (100 000 steps, full pre-training, 100 episodes
# every 5 000 steps; hours on a CPU). Safe to run again: the data is regenerated identically
# and an existing run is resumed (a finished one is just reported).
#   TASK=lever-pull PREFS=500 SEED=1 STEPS=20000 EVERY=2000 EPISODES_EVAL=100 deploy/main.sh
set -euo pipefail
source "$(dirname "$0")/env.sh"

PAPER=0
for arg in "$@"; do
    case $arg in
        --paper) PAPER=1 ;;
        -h|--help) sed -n 2,10p "$0"; exit 0 ;;
        *) echo "unknown argument $arg (try --help)" >&2; exit 2 ;;
    esac
done

"$MCP_ROOT/deploy/setup.sh"
cd "$MCP_ROOT"
unset RUST_BACKTRACE

TASK=${TASK:-drawer-open}
EPISODES=${EPISODES:-200}
PREFS=${PREFS:-1000}
SEED=${SEED:-0}
PORT=${PORT:-7447}
if [ "$PAPER" = 1 ]; then
    STEPS=${STEPS:-100000}; EVERY=${EVERY:-5000}; EPISODES_EVAL=${EPISODES_EVAL:-100}
    PRETRAIN=()
else
    # 25 reset seeds per evaluation, each played with the mean action and sampled: the 50
    # plays that 50 one-mode episodes were, so the job keeps its ~11 minutes on 2 cores.
    STEPS=${STEPS:-15000}; EVERY=${EVERY:-1500}; EPISODES_EVAL=${EPISODES_EVAL:-25}
    PRETRAIN=(--set reward.epochs=100 --set dynamics.max_epochs=10)
fi
ENDPOINT=tcp/127.0.0.1:$PORT
DIR=data/$TASK
RUN=main-$TASK-s$SEED
[ "$PAPER" = 1 ] && RUN=$RUN-paper
RUN_DIR=runs/$RUN
LOGS=$RUN_DIR/logs
mkdir -p "$DIR" "$LOGS"

echo "==> dataset: $TASK, $EPISODES episodes, seed $SEED"
"$MCP_BIN" gen-data --task "$TASK" --episodes "$EPISODES" --seed "$SEED" --out "$DIR/dataset.npz"
echo
echo "==> $PREFS preferences"
"$MCP_BIN" gen-prefs --data "$DIR/dataset.npz" -n "$PREFS" --seed "$SEED" --out "$DIR/prefs-$PREFS.npz"
echo
echo "==> validated files"
"$MCP_BIN" inspect --data "$DIR/dataset.npz" --prefs "$DIR/prefs-$PREFS.npz" \
    --results "docs/results/dataset-$TASK.json"

if (exec 3<>"/dev/tcp/127.0.0.1/$PORT") 2>/dev/null; then
    echo "error: something already listens on 127.0.0.1:$PORT; stop it or set PORT=..." >&2
    exit 1
fi
PIDS=()
cleanup() {
    for p in "${PIDS[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
    sleep 1
    for p in "${PIDS[@]}"; do kill -KILL "$p" 2>/dev/null || true; done
}
trap cleanup EXIT
trap 'exit 130' INT TERM

echo
echo "==> nodes: router $ENDPOINT, recorder, evaluators eval-a and eval-b (logs in $LOGS/)"
"$MCP_BIN" router --listen "$ENDPOINT" >"$LOGS/router.log" 2>&1 & PIDS+=($!)
for _ in $(seq 100); do (exec 3<>"/dev/tcp/127.0.0.1/$PORT") 2>/dev/null && break; sleep 0.1; done
"$MCP_BIN" recorder --router "$ENDPOINT" --dir runs --run "$RUN" --exit-when-complete \
    >"$LOGS/recorder.log" 2>&1 & RECORDER=$!; PIDS+=($RECORDER)
EVALS=()
for e in eval-a eval-b; do
    "$MCP_BIN" evaluator --router "$ENDPOINT" --id "$e" --run "$RUN" --episodes "$EPISODES_EVAL" \
        --seed "$SEED" >"$LOGS/$e.log" 2>&1 & EVALS+=($!); PIDS+=($!)
done

echo "==> MCP learner: $STEPS steps, a snapshot every $EVERY (paper defaults, Table 7 λ${PRETRAIN:+; reward 100 epochs, dynamics ≤ 10})"
TRAIN=("$MCP_BIN" train --data "$DIR/dataset.npz" --prefs "$DIR/prefs-$PREFS.npz" --task "$TASK"
       --run-dir "$RUN_DIR" --run-id "$RUN" --snapshot-every "$EVERY" --checkpoint-every "$EVERY"
       --router "$ENDPOINT" --linger 30)
if [ -f "$RUN_DIR/checkpoint.bin" ]; then
    TRAIN+=(--resume)
else
    TRAIN+=(--seed "$SEED" --steps "$STEPS" "${PRETRAIN[@]}")
fi
"${TRAIN[@]}" >"$LOGS/learner.log" 2>&1 & LEARNER=$!; PIDS+=($LEARNER)

echo "==> live (mcp watch --run $RUN); success rates appear as the evaluators finish"
"$MCP_BIN" watch --router "$ENDPOINT" --run "$RUN" --until-complete & WATCH=$!; PIDS+=($WATCH)
learner_ok=0
while kill -0 "$WATCH" 2>/dev/null; do
    if [ "$learner_ok" = 0 ] && ! kill -0 "$LEARNER" 2>/dev/null; then
        if wait "$LEARNER"; then learner_ok=1; else
            echo "error: the learner failed; the end of $LOGS/learner.log:" >&2
            tail -n 20 "$LOGS/learner.log" >&2; exit 1
        fi
    fi
    alive=0
    for p in "${EVALS[@]}"; do kill -0 "$p" 2>/dev/null && alive=$((alive + 1)); done
    if [ "$alive" = 0 ]; then
        echo "error: both evaluators stopped; see $LOGS/eval-a.log and $LOGS/eval-b.log" >&2
        tail -n 5 "$LOGS/eval-a.log" "$LOGS/eval-b.log" >&2; exit 1
    fi
    sleep 2
done
wait "$WATCH"
wait "$RECORDER" || true
echo
grep -h "complete: score" "$LOGS/recorder.log" || true
"$MCP_BIN" summarize --runs "$RUN_DIR" --data "$DIR/dataset.npz" --preferences "$PREFS"
echo "learning curve: $RUN_DIR/curve.png"
