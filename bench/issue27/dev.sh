#!/bin/bash
# Issue 27, the development stage of one trained variant (the protocol: docs/journal/causal_act_image_site.md).
#   bash bench/issue27/dev.sh RUN            e.g. RUN=/work/runs/img_p50_s0
# 1. the paired search in the training scene (250 iterations x 4 graphs, keep probability 0.5, rule lcb:2);
# 2. g* of the paper's rule (1[w > 0]) from the same fit;
# 3. 200 development episodes (seeds 100,000-100,199) of `distractors` and of the development shift
#    `distractors-front` under each g*, and under the full graph.
# Never `clean`, never the final seeds. Small outputs go to results/issue27_dev/<run name>; every evaluation in the
# development shift is logged to results/issue27_dev/ood_log.jsonl. Rerun to resume (search and evaluations resume).
set -e
RUN=$1; NAME=$(basename "$RUN")
REPO=$(cd "$(dirname "$0")/../.." && pwd)
CA="$REPO/.venv/bin/causal-act"; PY="$REPO/.venv/bin/python"
[ -x "$CA" ] || { CA=/work/main/.venv/bin/causal-act; PY=/work/main/.venv/bin/python; }
OUT=/work/main/results/issue27_dev/$NAME; LOG=/work/main/results/issue27_dev/ood_log.jsonl
mkdir -p "$OUT"
SEARCH=$RUN/search_paired
"$CA" search --ckpt "$RUN" --graphs-per-iteration 4 --keep-probability 0.5 --rule lcb:2 --iterations 250 \
  --workers 2 --out "$SEARCH" --ood-log "$LOG"
cp "$SEARCH"/search_summary.json "$SEARCH"/graph_best.json "$OUT/"
for f in graph_view search_fit graph_heatmap search_curve; do cp "$SEARCH/$f.png" "$OUT/"; done
"$PY" "$REPO/bench/issue27/graph_rule.py" "$SEARCH" --rule positive --out "$SEARCH/graph_positive.npy"
cp "$SEARCH/graph_positive.json" "$OUT/"
for graph in lcb2:$SEARCH/graph_best.npy positive:$SEARCH/graph_positive.npy full:full; do
  tag=${graph%%:*}; spec=${graph#*:}
  for scene in distractors distractors-front; do
    [ "$tag" = full ] && [ "$scene" = distractors ] && continue  # the full graph: only what the shift does to it
    "$CA" eval --ckpt "$RUN" --scene $scene --episodes 200 --seed-start 100000 --workers 2 --graph "$spec" \
      --out "$RUN/dev/${scene}_$tag" --ood-log "$LOG" --why "issue 27 development: $NAME, graph $tag"
    cp "$RUN/dev/${scene}_$tag/summary.json" "$OUT/${scene}_$tag.json"
  done
done
echo "done: $OUT"
