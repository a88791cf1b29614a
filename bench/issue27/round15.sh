#!/bin/bash
# Issue 27 round 15 (protocol: docs/journal/causal_act_image_site.md, "Round 15"): a longer stage 3.
#   bash bench/issue27/round15.sh SEED m2|l1 [dev]
# Stage 3 as M2's (round 10: from this machine's stage-1 model on the keep-0.5 search's g* itself,
# static_erasing=0.8, one thread), 3,000 steps (m2) or 3,600 (l1). With "dev": 200 development episodes (seeds
# 100,000+) of `distractors` and `distractors-front` under g*. Never `clean`, never the final seeds. Rerun to resume.
# Environment: DATA, WORK (models), STAGE1 (the stage-1 run), RESULTS (records; default results/issue27_dev/r15/sSEED),
# SEARCH (whose g*: default search_distractors, the S05 search; round 16: search_m4, its runs named r15_VARIANT_m4_sSEED),
# GRAPH and NAME (round 17: a g* file of its own, `causal-act search --keep-varying`'s, its runs named NAME_VARIANT_sSEED).
set -e
SEED=$1; VARIANT=$2; DEV=$3
REPO=$(cd "$(dirname "$0")/../.." && pwd)
PY=/work/main/.venv/bin/python; CA=/work/main/.venv/bin/causal-act
export PYTHONPATH=$REPO/src OMP_WAIT_POLICY=PASSIVE
DATA=${DATA:-/work/data/distractors_120x160}; WORK=${WORK:-/work/s24}
STAGE1=${STAGE1:-/work/s23/stage1_s$SEED}; [ "$SEED" = 2 ] && STAGE1=${STAGE1_2:-/work/s24/stage1_s2}
declare -A STEPS=([m2]=3000 [l1]=3600 [v1]=3000)  # v1: round 17, M2's recipe on GRAPH
steps=${STEPS[$VARIANT]:?variant is m2, l1 or v1}
G=$("$PY" -c "import json, sys; print(json.load(open(sys.argv[1]))['best_graph'])" \
  "$STAGE1/${SEARCH:=search_distractors}/search_summary.json")
R=$WORK/r15_${VARIANT}_s$SEED; [ "$SEARCH" = search_distractors ] || R=$WORK/r15_${VARIANT}_${SEARCH#search_}_s$SEED
if [ -n "$GRAPH" ]; then G=$(realpath "$GRAPH"); R=$WORK/${NAME:?GRAPH needs NAME}_${VARIANT}_s$SEED; fi
OUT=${RESULTS:-/work/main/results/issue27_dev/r15/s$SEED}/$VARIANT; LOG=/work/main/results/issue27_dev/ood_log.jsonl
mkdir -p "$OUT"
if [ ! -f "$R/summary.json" ]; then
  resume=""; [ -d "$R/last" ] && resume="--resume"
  /usr/bin/time -v "$CA" train --data "$DATA" --policy causal-act --preset cpu --seed "$SEED" --threads 1 \
    --precision fp32 --init-from "$STAGE1/best" --steps "$steps" --set graph_site=image \
    --set graph_granularity=token --set graph_encoding=add --set graph_sampling=per_sample --set graph_p=0 \
    --graph-anchor "$G" --set static_erasing=0.8 --out "$R" $resume >> "$R.log" 2>&1
fi
cp "$R/summary.json" "$OUT/train.json"
[ "$DEV" = dev ] || exit 0
for scene in distractors distractors-front; do
  "$CA" eval --ckpt "$R" --scene $scene --episodes 200 --seed-start 100000 --workers "${WORKERS:-1}" \
    --graph "$G" --out "$R/dev/$scene" --ood-log "$LOG" \
    --why "issue 27 round 15/16/17 development: seed $SEED $VARIANT under the g* $G"
  cp "$R/dev/$scene/summary.json" "$OUT/$scene.json"
done
echo "done: $OUT"
