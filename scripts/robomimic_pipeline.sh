#!/usr/bin/env bash
# Regenerate one robosuite task end to end: scripted demos -> raw and gripper/10 policies -> automatic K'
# for each -> the DP / DDIM / RTI-clip / RTI-scale comparison. Each stage is skipped when its output exists
# (delete it to redo); training resumes from runs/<name>/latest.safetensors if a run was interrupted.
# Usage: bash scripts/robomimic_pipeline.sh lift|can|square [robomimic_compare.py options...]
# Square as run for issue 15 (2-core budget: 25 search episodes, four K' candidates, no DDIM or scaled-DP rows):
#   bash scripts/robomimic_pipeline.sh square --search-episodes 25 --ks 1,3,6,12 --default-row --skip-rows dp-scaled,ddim
set -euo pipefail
cd "$(dirname "$0")/.."
task=${1:?usage: robomimic_pipeline.sh lift|can|square}
. .venv/bin/activate
out=results/robomimic_$task
mkdir -p "$out" checkpoints
data=data/${task}_scripted.hdf5
if [ ! -f "$data" ]; then
  rtidp demos "${task}_lowdim" --episodes 200 --out "$data" --workers 2 --stats "$out/demos.json"
fi
for name in "$task" "${task}_scale"; do
  if [ ! -f "checkpoints/$name.safetensors" ]; then
    resume=()
    [ -f "runs/$name/latest.safetensors" ] && resume=(--resume "runs/$name/latest.safetensors")
    rtidp train --config "configs/$name.json" --out "runs/$name" "${resume[@]}"
    cp "runs/$name/policy.safetensors" "checkpoints/$name.safetensors"
    cp "runs/$name/loss.png" "$out/loss_$name.png"
  fi
done
[ -f "$out/rti_steps_clip.json" ] || rtidp tune-k --checkpoint "checkpoints/$task.safetensors" --clip-factor 10 \
  --out "$out/rti_steps_clip.json" | tee "$out/tune_k_clip.txt"
[ -f "$out/rti_steps_scale.json" ] || rtidp tune-k --checkpoint "checkpoints/${task}_scale.safetensors" \
  --out "$out/rti_steps_scale.json" | tee "$out/tune_k_scale.txt"
python scripts/robomimic_compare.py --task "$task" --out "$out" "${@:2}" 2>&1 | grep --line-buffered -v "^\[robosuite" | tee "$out/compare.log"
