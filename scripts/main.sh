#!/usr/bin/env bash
# Quick start, part 1: set up, then compare DP, DDIM and RTI side by side on the bundled Push-T policy.
#   bash scripts/main.sh          20 test seeds, every row but the slow "DDPM-100, 1 action" (a few minutes here)
#   bash scripts/main.sh --full   the README's comparison: 50 test seeds, into results/pusht_compare (also without
#                                 "DDPM-100, 1 action": 300 x 100 NFE per episode; its README row is a separate eval)
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
. .venv/bin/activate
if [ "${1:-}" = "--full" ]; then
  shift
  rtidp compare --episodes 50 --skip 'DDPM-100, 1 action' --out results/pusht_compare "$@"
else
  rtidp compare --episodes 20 --skip 'DDPM-100, 1 action' --latency-calls 40 --out runs/quick_compare "$@"
fi
