#!/bin/bash
# Issue 27 round 3 (protocol: docs/journal/causal_act_image_site.md, "Round 3"), the stages after stage 1:
#   bash bench/issue27/round3.sh STAGE1_RUN ACT_DATA [dev]
# 2. the paired search of the stage-1 model (250 x 4 graphs, keep 0.5, rule lcb:2) -> g*;
# 3. two 3,000-step fine-tunes anchored at g*, side by side, one thread each: E1 (the other cells at a keep
#    probability uniform in [0, 1]) and E2 (g* itself);
# with "dev": 200 development episodes (seeds 100,000+) of `distractors` and `distractors-front` under g*.
# Never `clean`, never the final seeds. Rerun to resume (search, trainings and evaluations resume).
set -e
RUN=$1; DATA=$2; DEV=$3; NAME=$(basename "$RUN")
REPO=$(cd "$(dirname "$0")/../.." && pwd)
CA=/work/main/.venv/bin/causal-act
export PYTHONPATH=$REPO/src OMP_WAIT_POLICY=PASSIVE
OUT=/work/main/results/issue27_dev/r3_$NAME; LOG=/work/main/results/issue27_dev/ood_log.jsonl
mkdir -p "$OUT"
SEARCH=$RUN/search_paired
"$CA" search --ckpt "$RUN" --graphs-per-iteration 4 --keep-probability 0.5 --rule lcb:2 --iterations 250 \
  --workers 2 --out "$SEARCH" --ood-log "$LOG"
cp "$SEARCH"/search_summary.json "$SEARCH"/graph_best.json "$OUT/"
for f in graph_view search_fit graph_heatmap; do cp "$SEARCH/$f.png" "$OUT/"; done
SEED=$(python3 -c "import json;print(json.load(open('$RUN/run.json'))['plan']['seed'])")
adapt() {  # variant, extra --set options
  local v=$1; shift
  [ -f "$RUN-$v/summary.json" ] && return 0
  local resume=""; [ -d "$RUN-$v/last" ] && resume="--resume"
  "$CA" train --data "$DATA" --policy causal-act --preset cpu --seed "$SEED" --threads 1 --precision fp32 \
    --init-from "$RUN/best" --steps 3000 --set graph_site=image --set graph_granularity=token \
    --set graph_encoding=add --graph-anchor "$SEARCH/graph_best.npy" "$@" --out "$RUN-$v" $resume \
    > "$RUN-$v.log" 2>&1
}
adapt e1 --set graph_p=0 --set graph_p_max=1.0 & adapt e2 --set graph_p=0 & wait
for v in e1 e2; do cp "$RUN-$v/summary.json" "$OUT/train_$v.json"; done
[ "$DEV" = dev ] || exit 0
for v in e1 e2; do
  for scene in distractors distractors-front; do
    "$CA" eval --ckpt "$RUN-$v" --scene $scene --episodes 200 --seed-start 100000 --workers 2 \
      --graph "$SEARCH/graph_best.npy" --out "$RUN-$v/dev/$scene" --ood-log "$LOG" \
      --why "issue 27 round 3 development: $NAME-$v under its anchor g*"
    cp "$RUN-$v/dev/$scene/summary.json" "$OUT/${v}_$scene.json"
  done
done
echo "done: $OUT"
