#!/bin/bash
# Issue 27 round 4 (protocol: docs/journal/causal_act_image_site.md, "Round 4"): a larger search budget.
#   bash bench/issue27/round4.sh SEED [dev]
# 2. round 3's paired search of the study's stage-1 model causal_ft3k_sSEED (a copy of its 1,000 episodes)
#    extended to 750 x 4 = 3,000 episodes, rule lcb:2 -> g* of F1; the same episodes refit with lcb:1.5 -> F2
#    (with a fixed keep probability the proposals do not depend on the rule, so the copy's settings are edited
#    to the new rule and the search runs no new episode);
# 3. round 3's E2 for each: 3,000 steps from the stage-1 model on g* itself, side by side, one thread each;
# with "dev": 200 development episodes (seeds 100,000+) of `distractors` and `distractors-front` under g*.
# Never `clean`, never the final seeds. Rerun to resume (search, trainings and evaluations resume).
set -e
SEED=$1; DEV=$2
REPO=$(cd "$(dirname "$0")/../.." && pwd)
CA=/work/main/.venv/bin/causal-act
STUDY=${STUDY:-/work/study_ft}; WORK=${WORK:-/work/r4}
export PYTHONPATH=$REPO/src OMP_WAIT_POLICY=PASSIVE
STAGE1=$STUDY/runs/causal_ft3k_s$SEED; DATA=$STUDY/data/distractors
OUT=/work/main/results/issue27_dev/r4_s$SEED; LOG=/work/main/results/issue27_dev/ood_log.jsonl
mkdir -p "$OUT" "$WORK"
search() {  # folder, rule
  "$CA" search --ckpt "$STAGE1" --graphs-per-iteration 4 --keep-probability 0.5 --rule "$2" --iterations 750 \
    --workers 2 --out "$1" --ood-log "$LOG"
}
F1=$WORK/s$SEED-search-lcb2; F2=$WORK/s$SEED-search-lcb1.5
[ -d "$F1" ] || cp -r "$STUDY/search/causal_ft3k_s$SEED" "$F1"
search "$F1" lcb:2
if [ ! -d "$F2" ]; then
  cp -r "$F1" "$F2.tmp"
  sed -i 's/"rule": "lcb:2"/"rule": "lcb:1.5"/' "$F2.tmp/search_config.json"
  sed -i '1s/"rule": "lcb:2"/"rule": "lcb:1.5"/' "$F2.tmp/trace.jsonl"
  mv "$F2.tmp" "$F2"
fi
search "$F2" lcb:1.5
for v in f1 f2; do
  S=$F1; [ $v = f2 ] && S=$F2
  mkdir -p "$OUT/$v"
  cp "$S"/search_summary.json "$S"/graph_best.json "$OUT/$v/"
  for f in graph_view search_fit graph_heatmap; do cp "$S/$f.png" "$OUT/$v/"; done
done
adapt() {  # variant, its search folder
  local v=$1 S=$2 R=$WORK/s$SEED-$1
  [ -f "$R/summary.json" ] && return 0
  local resume=""; [ -d "$R/last" ] && resume="--resume"
  "$CA" train --data "$DATA" --policy causal-act --preset cpu --seed "$SEED" --threads 1 --precision fp32 \
    --init-from "$STAGE1/best" --steps 3000 --set graph_site=image --set graph_granularity=token \
    --set graph_encoding=add --set graph_p=0 --graph-anchor "$S/graph_best.npy" --out "$R" $resume > "$R.log" 2>&1
}
adapt f1 "$F1" & adapt f2 "$F2" & wait
for v in f1 f2; do cp "$WORK/s$SEED-$v/summary.json" "$OUT/$v/train.json"; done
[ "$DEV" = dev ] || exit 0
for v in f1 f2; do
  S=$F1; [ $v = f2 ] && S=$F2
  for scene in distractors distractors-front; do
    "$CA" eval --ckpt "$WORK/s$SEED-$v" --scene $scene --episodes 200 --seed-start 100000 --workers 2 \
      --graph "$S/graph_best.npy" --out "$WORK/s$SEED-$v/dev/$scene" --ood-log "$LOG" \
      --why "issue 27 round 4 development: seed $SEED $v under its g*"
    cp "$WORK/s$SEED-$v/dev/$scene/summary.json" "$OUT/$v/$scene.json"
  done
done
echo "done: $OUT"
