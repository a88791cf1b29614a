#!/bin/bash
# Issue 27 round 7 (protocol: docs/journal/causal_act_image_site.md, "Round 7"): a coarse-to-fine search, with
# image patches finer than the feature cells.
#   bash bench/issue27/round7.sh SEED [dev]          STAGES="1p" runs stage 1' only (to run two seeds side by side)
# 1. coarse: round 3's 1,000-episode paired search of the study's stage-1 model causal_ft3k_sSEED, refit with
#    lcb:1 (a copy; no new episode) -> the support, a token graph (the cells with any sign that the task needs them);
# 1'. 1,500 steps from the stage-1 model at patch:16x20 (2 x 2 patches a cell), every training graph a random part
#    of the support's patches (graph_anchor_mode=within, each kept at 0.5): the fine search's own distribution;
# 2. fine: 500 iterations x 4 graphs (2,000 episodes) of the stage-1' model within the support, keep 0.5, search
#    seeds from 201,000 (after the coarse search's 200,000-200,249); rule lcb:1.5 -> g** of J1; the same fit
#    with lcb:1 -> J2 (a copy; no new episode);
# 3. for each of J1, J2: 1,500 steps from the stage-1' model on g** itself (graph_p=0), side by side;
# with "dev": 200 development episodes (seeds 100,000+) of `distractors` and `distractors-front` under g**.
# Never `clean`, never the final seeds. Rerun to resume (searches, trainings and evaluations resume).
set -e
SEED=$1; DEV=$2
REPO=$(cd "$(dirname "$0")/../.." && pwd)
CA=/work/main/.venv/bin/causal-act; PY=/work/main/.venv/bin/python
STUDY=${STUDY:-/work/study_ft}; WORK=${WORK:-/work/r7}
export PYTHONPATH=$REPO/src OMP_WAIT_POLICY=PASSIVE
STAGE1=$STUDY/runs/causal_ft3k_s$SEED; DATA=$STUDY/data/distractors
OUT=/work/main/results/issue27_dev/r7_s$SEED; LOG=/work/main/results/issue27_dev/ood_log.jsonl
PATCH=patch:16x20
mkdir -p "$OUT" "$WORK"
GRAPH="--set graph_site=image --set graph_encoding=add --set graph_sampling=per_sample --set graph_granularity=$PATCH"

# 1. The coarse support: round 3's search refit with lcb:1.
C=$WORK/s$SEED-coarse-lcb1
if [ ! -f "$C/graph_best.npy" ]; then
  rm -rf "$C.tmp"; cp -r "$STUDY/search/causal_ft3k_s$SEED" "$C.tmp"
  sed -i 's/"rule": "lcb:2"/"rule": "lcb:1"/' "$C.tmp/search_config.json"
  sed -i '1s/"rule": "lcb:2"/"rule": "lcb:1"/' "$C.tmp/trace.jsonl"
  rm -f "$C.tmp/graph_best.npy" "$C.tmp/graph_best.json"
  mv "$C.tmp" "$C"
  "$CA" search --ckpt "$STAGE1" --graphs-per-iteration 4 --keep-probability 0.5 --rule lcb:1 --iterations 250 \
    --workers 2 --out "$C" --ood-log "$LOG" > "$C.log" 2>&1
fi
# The support at the patch granularity (every patch of a kept cell), the stage-1' anchor.
SUP=$WORK/s$SEED-support-patch.npy
[ -f "$SUP" ] || $PY -c "
import sys; from causal_act.policies.causal_act.graph import refine_graph
from causal_act.policies.causal_act.graph_io import load_graph, save_graph
g, _ = load_graph('$C/graph_best.npy')
from causal_act.policies.causal_act import causal_act_preset
save_graph('$SUP', refine_graph(g, '$PATCH', causal_act_preset('cpu').feature_shape()), meta={'granularity': '$PATCH', 'source': '$C'})"

train() {  # run folder, init checkpoint, steps, threads, options...
  local R=$1 INIT=$2 STEPS=$3 THREADS=$4; shift 4
  [ -f "$R/summary.json" ] && return 0
  local resume=""; [ -d "$R/last" ] && resume="--resume"
  "$CA" train --data "$DATA" --policy causal-act --preset cpu --seed "$SEED" --threads "$THREADS" --precision fp32 \
    --init-from "$INIT" --steps "$STEPS" $GRAPH "$@" --out "$R" $resume > "$R.log" 2>&1
}
# 1'. Stage 1': the fine search's distribution.
S1P=$WORK/s$SEED-stage1p
train "$S1P" "$STAGE1/best" 1500 "${THREADS:-1}" --set graph_anchor_mode=within --set graph_p=0.5 --graph-anchor "$SUP"
[ "$STAGES" = 1p ] && exit 0

# 2. The fine search within the support, and its second rule.
F1=$WORK/s$SEED-fine-lcb1.5; F2=$WORK/s$SEED-fine-lcb1
"$CA" search --ckpt "$S1P" --graphs-per-iteration 4 --keep-probability 0.5 --rule lcb:1.5 --iterations 500 \
  --seed-start 201000 --within "$C/graph_best.npy" --workers 2 --out "$F1" --ood-log "$LOG"
if [ ! -f "$F2/graph_best.npy" ]; then
  rm -rf "$F2.tmp"; cp -r "$F1" "$F2.tmp"
  sed -i 's/"rule": "lcb:1.5"/"rule": "lcb:1"/' "$F2.tmp/search_config.json"
  sed -i '1s/"rule": "lcb:1.5"/"rule": "lcb:1"/' "$F2.tmp/trace.jsonl"
  rm -f "$F2.tmp/graph_best.npy" "$F2.tmp/graph_best.json"
  mv "$F2.tmp" "$F2"
  "$CA" search --ckpt "$S1P" --graphs-per-iteration 4 --keep-probability 0.5 --rule lcb:1 --iterations 500 \
    --seed-start 201000 --within "$C/graph_best.npy" --workers 2 --out "$F2" --ood-log "$LOG" > "$F2.log" 2>&1
fi
mkdir -p "$OUT/coarse"
cp "$C"/search_summary.json "$C"/graph_best.json "$C"/graph_view.png "$OUT/coarse/"
for v in j1 j2; do
  S=$F1; [ $v = j2 ] && S=$F2
  mkdir -p "$OUT/$v"
  cp "$S"/search_summary.json "$S"/graph_best.json "$OUT/$v/"
  for f in graph_view search_fit graph_heatmap; do cp "$S/$f.png" "$OUT/$v/"; done
done
cp "$S1P/summary.json" "$OUT/stage1p_train.json"

# 3. Stage 3 on g** itself, J1 and J2 side by side.
train "$WORK/s$SEED-j1" "$S1P/best" 1500 1 --set graph_p=0 --graph-anchor "$F1/graph_best.npy" &
train "$WORK/s$SEED-j2" "$S1P/best" 1500 1 --set graph_p=0 --graph-anchor "$F2/graph_best.npy" &
wait
for v in j1 j2; do cp "$WORK/s$SEED-$v/summary.json" "$OUT/$v/train.json"; done
[ "$DEV" = dev ] || exit 0
for v in j1 j2; do
  S=$F1; [ $v = j2 ] && S=$F2
  for scene in distractors distractors-front; do
    "$CA" eval --ckpt "$WORK/s$SEED-$v" --scene $scene --episodes 200 --seed-start 100000 --workers 2 \
      --graph "$S/graph_best.npy" --out "$WORK/s$SEED-$v/dev/$scene" --ood-log "$LOG" \
      --why "issue 27 round 7 development: seed $SEED $v under its g**"
    cp "$WORK/s$SEED-$v/dev/$scene/summary.json" "$OUT/$v/$scene.json"
  done
done
echo "done: $OUT"
