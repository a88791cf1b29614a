#!/bin/bash
# Issue 27 round 11 (protocol: docs/journal/causal_act_image_site.md, "Round 11"): a wider g* from the same
# 3,000-episode search (lcb:1 = N1, lcb:0.5 = N2) with round 10's stage 3 (static_erasing=0.8), on all three seeds.
#   bash bench/issue27/round11.sh n1|n2|m2
# n1 / n2: per seed, g* by the rule (bench/issue27/graph_rule.py on the study's `causal_wide` search), 3,000 steps
# from the stage-1 model on g* itself, then 200 development episodes (seeds 100,000+) of `distractors` and
# `distractors-front` under g*. m2: the incumbent's (the study's `causal_se`) development evaluations on seeds 1 and 2
# (seed 0's are round 10's). One thread each; run two variants side by side. Never `clean`, never the final seeds.
# Rerun to resume.
set -e
V=$1
REPO=$(cd "$(dirname "$0")/../.." && pwd)
CA=/work/main/.venv/bin/causal-act
STUDY=${STUDY:-/work/study_ft}; WORK=${WORK:-/work/r11}
export PYTHONPATH=$REPO/src OMP_WAIT_POLICY=PASSIVE
DATA=$STUDY/data/distractors; LOG=$REPO/results/issue27_dev/ood_log.jsonl
declare -A Z=([n1]=1 [n2]=0.5)
mkdir -p "$WORK"
dev() {  # model folder, graph, seed
  local R=$1 G=$2 SEED=$3 OUT=$REPO/results/issue27_dev/r11/$V/s$3
  mkdir -p "$OUT"
  for scene in distractors distractors-front; do
    "$CA" eval --ckpt "$R" --scene $scene --episodes 200 --seed-start 100000 --workers 1 \
      --graph "$G" --out "$WORK/dev-$V-s$SEED/$scene" --ood-log "$LOG" \
      --why "issue 27 round 11 development: seed $SEED $V under its g*"
    cp "$WORK/dev-$V-s$SEED/$scene/summary.json" "$OUT/$scene.json"
  done
}
if [ "$V" = m2 ]; then
  for SEED in 1 2; do dev "$STUDY/runs/causal_se_s$SEED" "$STUDY/search/causal_wide_s$SEED/graph_best.npy" $SEED; done
  exit 0
fi
for SEED in 0 1 2; do
  G=$WORK/s$SEED-g-lcb${Z[$V]}.npy; R=$WORK/s$SEED-$V
  [ -f "$G" ] || "$(dirname "$CA")/python" "$REPO/bench/issue27/graph_rule.py" "$STUDY/search/causal_wide_s$SEED" --rule "lcb:${Z[$V]}" --out "$G"
  if [ ! -f "$R/summary.json" ]; then
    resume=""; [ -d "$R/last" ] && resume="--resume"
    "$CA" train --data "$DATA" --policy causal-act --preset cpu --seed "$SEED" --threads 1 --precision fp32 \
      --init-from "$STUDY/runs/causal_ft3k_s$SEED/best" --steps 3000 --set graph_site=image \
      --set graph_granularity=token --set graph_encoding=add --set graph_sampling=per_sample --set graph_p=0 \
      --graph-anchor "$G" --set static_erasing=0.8 --out "$R" $resume > "$R.log" 2>&1
  fi
  mkdir -p "$REPO/results/issue27_dev/r11/$V/s$SEED"; cp "$R/summary.json" "$REPO/results/issue27_dev/r11/$V/s$SEED/train.json"
done
for SEED in 0 1 2; do dev "$WORK/s$SEED-$V" "$WORK/s$SEED-g-lcb${Z[$V]}.npy" $SEED; done
echo "done: $V"
