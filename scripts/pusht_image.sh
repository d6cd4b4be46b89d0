#!/usr/bin/env bash
# Push-T image (issue 15): a DP on the 96x96 frame + agent position, its encoder trained from scratch here.
#   bash scripts/pusht_image.sh train     configs/pusht_image.json (small CNN encoder), resumable: rerun to continue;
#                                         bundles checkpoints/pusht_image.safetensors
#   bash scripts/pusht_image.sh compare   DP and RTI rows on 50 episodes of the test seeds 100000.. and of 500000..
#                                         (results/pusht_image/), latency with the encoder's share
#   bash scripts/pusht_image.sh all       both
# Never run two of these at once (2 cores): timings would overlap.
set -euo pipefail
cd "$(dirname "$0")/.."
. .venv/bin/activate
what="${1:-all}"
run=runs/pusht_image
mkdir -p results/pusht_image checkpoints
if [ "$what" = train ] || [ "$what" = all ]; then
  resume=()
  [ -f "$run/latest.safetensors" ] && resume=(--resume "$run/latest.safetensors")
  rtidp train --config configs/pusht_image.json --out "$run" "${resume[@]}"
  cp "$run/policy.safetensors" checkpoints/pusht_image.safetensors
  cp "$run/log.jsonl" results/pusht_image/train_log.jsonl
  cp "$run/loss.png" results/pusht_image/loss.png
fi
if [ "$what" = compare ] || [ "$what" = all ]; then
  for seeds in 100000 500000; do
    rtidp compare --checkpoint checkpoints/pusht_image.safetensors --rows configs/compare/pusht_image.json \
      --episodes 50 --seed-start "$seeds" --out "results/pusht_image/compare_$seeds"
  done
fi
