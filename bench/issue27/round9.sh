#!/bin/bash
# Issue 27 round 9 (protocol: docs/journal/causal_act_image_site.md, "Round 9"): static-object erasing in stage 3.
#   bash bench/issue27/round9.sh SEED [dev]        (L1 needs bench/issue27/round7.sh SEED: its stage 1' and fine search)
# Side by side, one thread each, every training image's static objects (data/static_objects.py) each erased with
# probability 0.5 (static_erasing=0.5): L1 = round 7's J2 (1,500 steps from the stage-1' model on its g**, the fine
# search's lcb:1 graph); L2 = round 3's E2 (3,000 steps from the study's stage-1 model on round 3's g*). With "dev":
# 200 development episodes (seeds 100,000+) of `distractors` and `distractors-front` under each one's graph.
# Never `clean`, never the final seeds. Rerun to resume.
set -e
SEED=$1; DEV=$2
REPO=$(cd "$(dirname "$0")/../.." && pwd)
CA=/work/main/.venv/bin/causal-act
STUDY=${STUDY:-/work/study_ft}; WORK=${WORK:-/work/r7}
export PYTHONPATH=$REPO/src OMP_WAIT_POLICY=PASSIVE
DATA=$STUDY/data/distractors
OUT=/work/main/results/issue27_dev/r9_s$SEED; LOG=/work/main/results/issue27_dev/ood_log.jsonl
declare -A INIT=([l1]=$WORK/s$SEED-stage1p/best [l2]=$STUDY/runs/causal_ft3k_s$SEED/best)
declare -A GRAPH=([l1]=$WORK/s$SEED-fine-lcb1/graph_best.npy [l2]=$STUDY/search/causal_ft3k_s$SEED/graph_best.npy)
declare -A STEPS=([l1]=1500 [l2]=3000)
declare -A GRAN=([l1]=patch:16x20 [l2]=token)
mkdir -p "$OUT"
adapt() {  # variant
  local v=$1 R=$WORK/s$SEED-$1
  [ -f "$R/summary.json" ] && return 0
  local resume=""; [ -d "$R/last" ] && resume="--resume"
  "$CA" train --data "$DATA" --policy causal-act --preset cpu --seed "$SEED" --threads 1 --precision fp32 \
    --init-from "${INIT[$v]}" --steps "${STEPS[$v]}" --set graph_site=image --set graph_granularity="${GRAN[$v]}" \
    --set graph_encoding=add --set graph_sampling=per_sample --set graph_p=0 --graph-anchor "${GRAPH[$v]}" \
    --set static_erasing=0.5 --out "$R" $resume > "$R.log" 2>&1
}
for v in l1 l2; do adapt $v & done; wait
for v in l1 l2; do mkdir -p "$OUT/$v"; cp "$WORK/s$SEED-$v/summary.json" "$OUT/$v/train.json"; done
[ "$DEV" = dev ] || exit 0
for v in l1 l2; do
  for scene in distractors distractors-front; do
    "$CA" eval --ckpt "$WORK/s$SEED-$v" --scene $scene --episodes 200 --seed-start 100000 --workers 2 \
      --graph "${GRAPH[$v]}" --out "$WORK/s$SEED-$v/dev/$scene" --ood-log "$LOG" \
      --why "issue 27 round 9 development: seed $SEED $v under its graph"
    cp "$WORK/s$SEED-$v/dev/$scene/summary.json" "$OUT/$v/$scene.json"
  done
done
echo "done: $OUT"
