#!/bin/bash
# Issue 27 round 12 (protocol: docs/journal/causal_act_image_site.md, "Round 12"): M2's models and g* queried more
# often at test time (P1 every 25 steps, P2 every 10), 200 development episodes (seeds 100,000+) of `distractors`
# and `distractors-front`, each training seed. One worker; run both side by side. Never `clean`, never the final
# seeds. Rerun to resume.
#   bash bench/issue27/round12.sh p1|p2
set -e
V=$1
REPO=$(cd "$(dirname "$0")/../.." && pwd)
CA=/work/main/.venv/bin/causal-act
STUDY=${STUDY:-/work/study_ft}; WORK=${WORK:-/work/r12}
export PYTHONPATH=$REPO/src OMP_WAIT_POLICY=PASSIVE
LOG=$REPO/results/issue27_dev/ood_log.jsonl
declare -A Q=([p1]=25 [p2]=10)
for SEED in 0 1 2; do
  OUT=$REPO/results/issue27_dev/r12/$V/s$SEED; mkdir -p "$OUT"
  for scene in distractors distractors-front; do
    "$CA" eval --ckpt "$STUDY/runs/causal_se_s$SEED" --scene $scene --episodes 200 --seed-start 100000 --workers 1 \
      --graph "$STUDY/search/causal_wide_s$SEED/graph_best.npy" --query-every "${Q[$V]}" --videos 0 \
      --out "$WORK/dev-$V-s$SEED/$scene" --ood-log "$LOG" \
      --why "issue 27 round 12 development: seed $SEED M2 queried every ${Q[$V]}"
    cp "$WORK/dev-$V-s$SEED/$scene/summary.json" "$OUT/$scene.json"
  done
done
echo "done: $V"
