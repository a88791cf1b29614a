#!/bin/bash
# Issue 27 round 8 (protocol: docs/journal/causal_act_image_site.md, "Round 8"): round 7's J2 graph (the fine
# search's lcb:1 g**) with stage 3's training options of rounds 5 and 6.
#   bash bench/issue27/round8.sh SEED [dev]        (after bench/issue27/round7.sh SEED: its stage 1' and fine search)
# Stage 3: 1,500 steps from round 7's stage-1' model, side by side, one thread each: K1 on g** itself with Random
# Erasing of 32 rectangles a training image (round 6's I2); K2 on random parts of g** (graph_anchor_mode=within,
# keep probability uniform in [0.5, 1] a sample; round 5's H1). With "dev": 200 development episodes (seeds
# 100,000+) of `distractors` and `distractors-front` under g**. Never `clean`, never the final seeds. Rerun to resume.
set -e
SEED=$1; DEV=$2
REPO=$(cd "$(dirname "$0")/../.." && pwd)
CA=/work/main/.venv/bin/causal-act
STUDY=${STUDY:-/work/study_ft}; WORK=${WORK:-/work/r7}
export PYTHONPATH=$REPO/src OMP_WAIT_POLICY=PASSIVE
DATA=$STUDY/data/distractors; S1P=$WORK/s$SEED-stage1p; G=$WORK/s$SEED-fine-lcb1/graph_best.npy
OUT=/work/main/results/issue27_dev/r8_s$SEED; LOG=/work/main/results/issue27_dev/ood_log.jsonl
mkdir -p "$OUT"
adapt() {  # variant, extra --set options
  local v=$1 R=$WORK/s$SEED-$1; shift
  [ -f "$R/summary.json" ] && return 0
  local resume=""; [ -d "$R/last" ] && resume="--resume"
  "$CA" train --data "$DATA" --policy causal-act --preset cpu --seed "$SEED" --threads 1 --precision fp32 \
    --init-from "$S1P/best" --steps 1500 --set graph_site=image --set graph_granularity=patch:16x20 \
    --set graph_encoding=add --set graph_sampling=per_sample --graph-anchor "$G" "$@" --out "$R" $resume > "$R.log" 2>&1
}
declare -A OPTS=([k1]="--set graph_p=0 --set image_erasing=32"
                 [k2]="--set graph_anchor_mode=within --set graph_p=0.5 --set graph_p_max=1.0")
for v in k1 k2; do adapt $v ${OPTS[$v]} & done; wait
for v in k1 k2; do mkdir -p "$OUT/$v"; cp "$WORK/s$SEED-$v/summary.json" "$OUT/$v/train.json"; done
[ "$DEV" = dev ] || exit 0
for v in k1 k2; do
  for scene in distractors distractors-front; do
    "$CA" eval --ckpt "$WORK/s$SEED-$v" --scene $scene --episodes 200 --seed-start 100000 --workers 2 \
      --graph "$G" --out "$WORK/s$SEED-$v/dev/$scene" --ood-log "$LOG" \
      --why "issue 27 round 8 development: seed $SEED $v under its g**"
    cp "$WORK/s$SEED-$v/dev/$scene/summary.json" "$OUT/$v/$scene.json"
  done
done
echo "done: $OUT"
