#!/bin/bash
# Issue 27 round 13 (protocol: docs/journal/causal_act_image_site.md, "Round 13"): M2's stage 3 started from the
# seed's ACT instead of its stage-1 model (Q1), then 200 development episodes (seeds 100,000+) of `distractors`
# and `distractors-front` under g*. One thread; run two seeds side by side. Never `clean`, never the final seeds.
#   bash bench/issue27/round13.sh SEED
set -e
SEED=$1
REPO=$(cd "$(dirname "$0")/../.." && pwd)
CA=/work/main/.venv/bin/causal-act
STUDY=${STUDY:-/work/study_ft}; WORK=${WORK:-/work/r13}
export PYTHONPATH=$REPO/src OMP_WAIT_POLICY=PASSIVE
LOG=$REPO/results/issue27_dev/ood_log.jsonl
G=$STUDY/search/causal_wide_s$SEED/graph_best.npy; R=$WORK/s$SEED-q1; OUT=$REPO/results/issue27_dev/r13/q1/s$SEED
mkdir -p "$WORK" "$OUT"
if [ ! -f "$R/summary.json" ]; then
  resume=""; [ -d "$R/last" ] && resume="--resume"
  "$CA" train --data "$STUDY/data/distractors" --policy causal-act --preset cpu --seed "$SEED" --threads 1 \
    --precision fp32 --init-from "$STUDY/runs/act_s$SEED/best" --steps 3000 --set graph_site=image \
    --set graph_granularity=token --set graph_encoding=add --set graph_sampling=per_sample --set graph_p=0 \
    --graph-anchor "$G" --set static_erasing=0.8 --out "$R" $resume > "$R.log" 2>&1
fi
cp "$R/summary.json" "$OUT/train.json"
for scene in distractors distractors-front; do
  "$CA" eval --ckpt "$R" --scene $scene --episodes 200 --seed-start 100000 --workers 1 --graph "$G" --videos 0 \
    --out "$WORK/dev-q1-s$SEED/$scene" --ood-log "$LOG" --why "issue 27 round 13 development: seed $SEED Q1 under its g*"
  cp "$WORK/dev-q1-s$SEED/$scene/summary.json" "$OUT/$scene.json"
done
echo "done: Q1 seed $SEED"
