#!/usr/bin/env bash
# robosuite Square (issue 15) end to end on a 2-core budget: scripted demos -> raw and gripper/10 policies
# (4,000 steps each) -> automatic K' -> step-list search on 25 episodes of seeds 200000.. over K' in {1,3,6,12}
# (+ the automatic one) -> DP / RTI-clip / RTI-scale / rtidp's default on 50 held-out episodes (100000..).
# Each stage is skipped when its output exists; training resumes from runs/<name>/latest.safetensors.
set -euo pipefail
cd "$(dirname "$0")/.."
. .venv/bin/activate
out=results/robomimic_square
mkdir -p "$out" checkpoints
[ -f data/square_scripted.hdf5 ] || rtidp demos square_lowdim --episodes 200 --out data/square_scripted.hdf5 \
  --workers 2 --json "$out/demos.json"
for name in square square_scale; do
  if [ ! -f "checkpoints/$name.safetensors" ]; then
    resume=()
    [ -f "runs/$name/latest.safetensors" ] && resume=(--resume "runs/$name/latest.safetensors")
    rtidp train --config "configs/$name.json" --out "runs/$name" "${resume[@]}"
    cp "runs/$name/policy.safetensors" "checkpoints/$name.safetensors"
    cp "runs/$name/loss.png" "$out/loss_$name.png"
  fi
done
[ -f "$out/rti_steps_clip.json" ] || rtidp tune-k --checkpoint checkpoints/square.safetensors --clip-factor 10 \
  --out "$out/rti_steps_clip.json" | tee "$out/tune_k_clip.txt"
[ -f "$out/rti_steps_scale.json" ] || rtidp tune-k --checkpoint checkpoints/square_scale.safetensors \
  --out "$out/rti_steps_scale.json" | tee "$out/tune_k_scale.txt"
python scripts/robomimic_compare.py --task square --search-episodes 25 --ks 1,3,6,12 --default-row \
  --skip-rows dp-scaled,ddim 2>&1 | grep --line-buffered -v "^\[robosuite" | tee "$out/compare.log"
