#!/usr/bin/env bash
# `make demo`: start reward-server on the shipped model, train the Snake for a short run with a
# progress bar, print where the plots are, and stop the server.
set -euo pipefail
cd "$(dirname "$0")/.."
MODEL=${MODEL:-models/tiny-clip}
STEPS=${STEPS:-6000}
PROMPT=${PROMPT:-a red snake}
OUT=${OUT:-runs/demo}
LOG=$(mktemp)
./target/release/reward-server --model "$MODEL" --listen 127.0.0.1:0 --no-metrics >"$LOG" 2>&1 &
SERVER=$!
trap 'kill $SERVER 2>/dev/null || true; rm -f "$LOG"' EXIT
for _ in $(seq 1 100); do
  ADDR=$(sed -n 's/^reward-server listening on //p' "$LOG")
  [ -n "$ADDR" ] && break
  kill -0 $SERVER 2>/dev/null || { cat "$LOG"; exit 1; }
  sleep 0.2
done
[ -n "${ADDR:-}" ] || { echo "reward-server did not start"; cat "$LOG"; exit 1; }
echo "reward-server on $ADDR with $MODEL"
./target/release/snake-ppo --server "http://$ADDR" --prompt "$PROMPT" --steps "$STEPS" --out "$OUT"
echo "plots and frames: $OUT/learning_curve.png $OUT/final_frame.png $OUT/best_frame.png"
