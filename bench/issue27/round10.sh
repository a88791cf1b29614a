#!/bin/bash
# Issue 27 round 10 (protocol: docs/journal/causal_act_image_site.md, "Round 10"): static-object erasing on round
# 4's F2 graph (the 3,000-episode search of the study's stage-1 model, lcb:1.5; bench/issue27/round4.sh's search).
#   bash bench/issue27/round10.sh SEED [dev]
# Side by side, one thread each: 3,000 steps from the stage-1 model on g* itself with static_erasing=0.5 (M1) or
# 0.8 (M2). With "dev": 200 development episodes (seeds 100,000+) of `distractors` and `distractors-front` under g*.
# Never `clean`, never the final seeds. Rerun to resume.
set -e
SEED=$1; DEV=$2
REPO=$(cd "$(dirname "$0")/../.." && pwd)
CA=/work/main/.venv/bin/causal-act
STUDY=${STUDY:-/work/study_ft}; WORK=${WORK:-/work/r7}
export PYTHONPATH=$REPO/src OMP_WAIT_POLICY=PASSIVE
DATA=$STUDY/data/distractors; STAGE1=$STUDY/runs/causal_ft3k_s$SEED; G=/work/r4/s$SEED-search-lcb1.5/graph_best.npy
OUT=/work/main/results/issue27_dev/r10_s$SEED; LOG=/work/main/results/issue27_dev/ood_log.jsonl
declare -A P=([m1]=0.5 [m2]=0.8)
mkdir -p "$OUT"
adapt() {  # variant
  local v=$1 R=$WORK/s$SEED-$1
  [ -f "$R/summary.json" ] && return 0
  local resume=""; [ -d "$R/last" ] && resume="--resume"
  "$CA" train --data "$DATA" --policy causal-act --preset cpu --seed "$SEED" --threads 1 --precision fp32 \
    --init-from "$STAGE1/best" --steps 3000 --set graph_site=image --set graph_granularity=token \
    --set graph_encoding=add --set graph_sampling=per_sample --set graph_p=0 --graph-anchor "$G" \
    --set static_erasing="${P[$v]}" --out "$R" $resume > "$R.log" 2>&1
}
for v in m1 m2; do adapt $v & done; wait
for v in m1 m2; do mkdir -p "$OUT/$v"; cp "$WORK/s$SEED-$v/summary.json" "$OUT/$v/train.json"; done
[ "$DEV" = dev ] || exit 0
for v in m1 m2; do
  for scene in distractors distractors-front; do
    "$CA" eval --ckpt "$WORK/s$SEED-$v" --scene $scene --episodes 200 --seed-start 100000 --workers 2 \
      --graph "$G" --out "$WORK/s$SEED-$v/dev/$scene" --ood-log "$LOG" \
      --why "issue 27 round 10 development: seed $SEED $v under its g*"
    cp "$WORK/s$SEED-$v/dev/$scene/summary.json" "$OUT/$v/$scene.json"
  done
done
echo "done: $OUT"
