#!/bin/bash
# Issue 27 round 14 (protocol: docs/journal/causal_act_image_site.md, "Round 14"): the search's keep probability.
#   bash bench/issue27/round14.sh SEED [WORKERS]
# 1. S05: session 23's paired search of this machine's stage-1 model (750 x 4, keep 0.5, lcb:1.5), resumed from
#    its trace if it is not finished;
# 2. S08: the same search (same search seeds) with --keep-probability 0.8, to STAGE1/search_k08;
# 3. the fits of both: the additive and moving surrogates' LOO R^2 (search_surrogates.py) and the comparison
#    (round14_compare.py), copied with the searches' summaries and pictures to results/issue27_dev/s24/.
# Only the training scene's search seeds (200,000+); nothing is evaluated. Rerun to resume.
set -e
SEED=$1; WORKERS=${2:-1}
REPO=$(cd "$(dirname "$0")/../.." && pwd)
PY=/work/main/.venv/bin/python; CA=/work/main/.venv/bin/causal-act
export PYTHONPATH=$REPO/src OMP_WAIT_POLICY=PASSIVE
STAGE1=${STAGE1:-/work/s23/stage1_s$SEED}
OUT=/work/main/results/issue27_dev/s24/s$SEED; LOG=/work/main/results/issue27_dev/ood_log.jsonl
mkdir -p "$OUT"
search() {  # keep probability, folder
  "$CA" search --ckpt "$STAGE1" --graphs-per-iteration 4 --keep-probability "$1" --rule lcb:1.5 --iterations 750 \
    --workers "$WORKERS" --out "$2" --ood-log "$LOG"
}
search 0.5 "$STAGE1/search_distractors"
search 0.8 "$STAGE1/search_k08"
for design in S05:search_distractors S08:search_k08; do
  name=${design%%:*}; S=$STAGE1/${design#*:}
  mkdir -p "$OUT/$name"
  cp "$S"/search_summary.json "$S"/search_config.json "$OUT/$name/"
  for f in graph_view search_fit graph_heatmap; do cp "$S/$f.png" "$OUT/$name/"; done
  "$PY" "$REPO/bench/issue27/search_surrogates.py" "$S" --ckpt "$STAGE1" --out "$OUT/$name/surrogates.json"
done
"$PY" "$REPO/bench/issue27/round14_compare.py" "$STAGE1/search_distractors" "$STAGE1/search_k08" \
  --out "$OUT/compare.json"
echo "done: $OUT"
