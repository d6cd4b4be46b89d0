#!/usr/bin/env bash
# Issue 16's Push-T study: every warm-start variant as one `rtidp eval` per seed range (50 episodes, batch 25,
# 2 workers; a rerun gives the same per-episode scores). Variants were chosen on seeds 200000 and 300000 and the
# two finalists (plus DP and the plain warm starts) confirmed on 600000 and 700000, used by nothing else.
# Output: results/rti_study/runs/<name>_<seed>.json; `python scripts/rti_study_table.py` writes the table.
#   bash scripts/rti_study.sh [search|confirm|robomimic|all]   (search ~25 min, confirm ~9, robomimic ~20 on 2 cores)
set -euo pipefail
cd "$(dirname "$0")/.."
[ -d .venv ] || bash scripts/setup.sh
. .venv/bin/activate
OUT=results/rti_study/runs
mkdir -p "$OUT"
run() {  # run NAME "ARGS" SEED...   (Push-T, the bundled policy)
  runon pusht_state "" "$@"
}
runon() {  # runon TASK CHECKPOINT NAME "ARGS" SEED...   (file names: <name>_<seed>, robosuite ones prefixed by the task)
  local task=$1 ckpt=$2 name=$3 args=$4; shift 4
  local prefix="" flag=""
  [ -n "$ckpt" ] && prefix="${task}_" && flag="--checkpoint $ckpt"
  for s in "$@"; do
    local f="$OUT/${prefix}${name}_${s}.json"
    [ -f "$f" ] && continue
    echo "== $prefix$name seeds $s.." >&2
    rtidp eval $flag $args --episodes 50 --seed-start "$s" --batch 25 --workers 2 --json "$f" > /dev/null
  done
}
R="--sampler rti --guess renoise"
D10="--first-kind ddim --num-inference-steps 10"
what=${1:-all}
finalists() {  # finalists SEED...: DP and the warm starts taken on to the confirmation seeds
  run dp "--sampler ddpm" "$@"
  run rn210 "$R --rti-steps 2,1,0 --execute one" "$@"
  run rn210ref16d10 "$R --rti-steps 2,1,0 --refresh 16 $D10 --execute one" "$@"
  run rn30s8 "$R --rti-steps 30,15,7,3,0 --n-action-steps 8" "$@"
}
if [ "$what" = search ] || [ "$what" = all ]; then
  S="200000 300000"
  finalists $S
  run rn43210 "$R --rti-steps 4,3,2,1,0 --execute one" $S
  run rn420 "$R --rti-steps 4,2,0 --execute one" $S
  run rn840 "$R --rti-steps 8,4,0 --execute one" $S
  run rn210ext "$R --rti-steps 2,1,0 --tail extrapolate --execute one" $S
  run rn210ens0.5 "$R --rti-steps 2,1,0 --ensemble 0.5 --execute one" $S
  run rn210ens0.1 "$R --rti-steps 2,1,0 --ensemble 0.1 --execute one" $S
  run rn210up "$R --rti-steps 2,1,0 --escalate 0.0285 --escalate-steps 10,5,0 --execute one" $S
  run rn210ref8 "$R --rti-steps 2,1,0 --refresh 8 --execute one" $S
  run rn210ref8d10 "$R --rti-steps 2,1,0 --refresh 8 $D10 --execute one" $S
  run rn210ref12d10 "$R --rti-steps 2,1,0 --refresh 12 $D10 --execute one" $S
  run rn210ref32d10 "$R --rti-steps 2,1,0 --refresh 32 $D10 --execute one" $S
  run rn210ref16d5 "$R --rti-steps 2,1,0 --refresh 16 --first-kind ddim --num-inference-steps 5 --execute one" $S
  run rn210ref16d20 "$R --rti-steps 2,1,0 --refresh 16 --first-kind ddim --num-inference-steps 20 --execute one" $S
  run raw210ref16d10 "--sampler rti --guess raw --rti-steps 2,1,0 --refresh 16 $D10 --execute one" $S
  run rn420ref16d10 "$R --rti-steps 4,2,0 --refresh 16 $D10 --execute one" $S
  run rn210x2 "$R --rti-steps 2,1,0 --n-action-steps 2" $S
  run rn840x4 "$R --rti-steps 8,4,0 --n-action-steps 4" $S
  run rn1050x4 "$R --rti-steps 10,5,0 --n-action-steps 4" $S
  run rn20x2 "$R --rti-steps 20,10,5,2,0 --n-action-steps 2" $S
  run rn20x4 "$R --rti-steps 20,10,5,2,0 --n-action-steps 4" $S
  run rn20x8 "$R --rti-steps 20,10,5,2,0 --n-action-steps 8" $S
  run rn30x6 "$R --rti-steps 30,20,10,5,0 --n-action-steps 6" $S
  run rn30x8 "$R --rti-steps 30,20,10,5,0 --n-action-steps 8" $S
  run rn40x8 "$R --rti-steps 40,30,20,10,0 --n-action-steps 8" $S
  run rn50x8 "$R --rti-steps 50,30,15,5,0 --n-action-steps 8" $S
  run ddim10x8 "--sampler ddim --num-inference-steps 10 --n-action-steps 8" $S
fi
if [ "$what" = confirm ] || [ "$what" = all ]; then
  C="600000 700000"
  finalists $C
  run raw210 "--sampler rti --guess raw --rti-steps 2,1,0 --execute one" $C
fi
if [ "$what" = robomimic ] || [ "$what" = all ]; then  # the default on Can and Lift (RTI-clip: raw-gripper policies)
  DEF="--sampler rti --clip-factor 10 --guess renoise --rti-steps 30,15,7,3,0 --n-action-steps 8"
  runon can checkpoints/can.safetensors rn30s8 "$DEF" 200000 100000 400000
  runon can checkpoints/can.safetensors rn30x8 "--sampler rti --clip-factor 10 --guess renoise --rti-steps 30,20,10,5,0 --n-action-steps 8" 200000
  runon can checkpoints/can.safetensors raw15x8 "--sampler rti --clip-factor 10 --guess raw --rti-steps 15,14,13,12,11,10,9,8,7,6,5,4,3,2,1,0 --n-action-steps 8" 200000
  runon can checkpoints/can.safetensors dp "--sampler ddpm" 100000 400000
  runon lift checkpoints/lift.safetensors rn30s8 "$DEF" 100000 200000
fi
python scripts/rti_study_table.py
