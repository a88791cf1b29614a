#!/bin/bash
# Issue 27 rounds 5 and 6 (protocol: docs/journal/causal_act_image_site.md, "Round 5", "Round 6"): stage 3 on
# round 4's g* with other training options.
#   bash bench/issue27/round5.sh SEED [dev]                 round 5: H1 and H2
#   ROUND=6 bash bench/issue27/round5.sh SEED [dev]         round 6: I1 and I2 (VARIANTS="i1" runs one)
# g* = round 4's lcb:1.5 graph of the 3,000-episode search (bench/issue27/round4.sh, or its search part);
# two 3,000-step fine-tunes of the study's stage-1 model causal_ft3k_sSEED with graph_anchor_mode=within, side by
# side, one thread each: H1 (keep probability uniform in [0.5, 1] per sample) and H2 (0.8); round 6: F2's
# fine-tune (graph_p=0: g* itself) with Random Erasing of 12 (I1) or 32 (I2) rectangles a training image;
# with "dev": 200 development episodes (seeds 100,000+) of `distractors` and `distractors-front` under g*.
# Never `clean`, never the final seeds. Rerun to resume (trainings and evaluations resume).
set -e
SEED=$1; DEV=$2
REPO=$(cd "$(dirname "$0")/../.." && pwd)
CA=/work/main/.venv/bin/causal-act
STUDY=${STUDY:-/work/study_ft}; WORK=${WORK:-/work/r4}
export PYTHONPATH=$REPO/src OMP_WAIT_POLICY=PASSIVE
STAGE1=$STUDY/runs/causal_ft3k_s$SEED; DATA=$STUDY/data/distractors
G=$WORK/s$SEED-search-lcb1.5/graph_best.npy
ROUND=${ROUND:-5}; OUT=/work/main/results/issue27_dev/r${ROUND}_s$SEED; LOG=/work/main/results/issue27_dev/ood_log.jsonl
mkdir -p "$OUT"
adapt() {  # variant, extra --set options
  local v=$1 R=$WORK/s$SEED-$1; shift
  [ -f "$R/summary.json" ] && return 0
  local resume=""; [ -d "$R/last" ] && resume="--resume"
  "$CA" train --data "$DATA" --policy causal-act --preset cpu --seed "$SEED" --threads 1 --precision fp32 \
    --init-from "$STAGE1/best" --steps 3000 --set graph_site=image --set graph_granularity=token \
    --set graph_encoding=add --set graph_sampling=per_sample --graph-anchor "$G" "$@" --out "$R" $resume \
    > "$R.log" 2>&1
}
declare -A OPTS=([h1]="--set graph_anchor_mode=within --set graph_p=0.5 --set graph_p_max=1.0"
                 [h2]="--set graph_anchor_mode=within --set graph_p=0.8"
                 [i1]="--set graph_p=0 --set image_erasing=12" [i2]="--set graph_p=0 --set image_erasing=32")
[ "$ROUND" = 6 ] && DEFAULT="i1 i2" || DEFAULT="h1 h2"
VARIANTS=${VARIANTS:-$DEFAULT}
for v in $VARIANTS; do adapt $v ${OPTS[$v]} & done; wait
for v in $VARIANTS; do mkdir -p "$OUT/$v"; cp "$WORK/s$SEED-$v/summary.json" "$OUT/$v/train.json"; done
[ "$DEV" = dev ] || exit 0
for v in $VARIANTS; do
  for scene in distractors distractors-front; do
    "$CA" eval --ckpt "$WORK/s$SEED-$v" --scene $scene --episodes 200 --seed-start 100000 --workers 2 \
      --graph "$G" --out "$WORK/s$SEED-$v/dev/$scene" --ood-log "$LOG" \
      --why "issue 27 round $ROUND development: seed $SEED $v under its g*"
    cp "$WORK/s$SEED-$v/dev/$scene/summary.json" "$OUT/$v/$scene.json"
  done
done
echo "done: $OUT"
