#!/bin/bash
# The frozen preset's ACT seed 0 on development seeds (issue 11, items 1 and 5), from the study's own training
# (/work/study_cpu/runs/act_s0, 12,000 steps): its learning curve beside the two 12,000-step runs the study
# reuses (ACT seed 1, Causal-ACT seed 0; their points are copied, not re-evaluated), then the layout check
# (distractors and clean on dev seeds 100000-100049, `best`, the clean run logged). Waits for the training;
# rerun to resume. Runs niced with one thread, beside the study.
cd ${WT:-/work/wt_study}
export PYTHONPATH=$PWD/src OMP_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE
PY=/work/main/.venv/bin/python; CA=/work/main/.venv/bin/causal-act
RUN=/work/study_cpu/runs/act_s0; OUT=/work/main/results/cpu_frozen_dev; mkdir -p $OUT/layout
for f in causal_ps act_s1_12k; do [ -f $OUT/$f.json ] || cp /work/main/results/causal_candidates/$f.json $OUT/; done
until [ -f $RUN/summary.json ]; do sleep 300; done
nice -n 10 $PY bench/dev_curves.py --run act_s0_12k=$RUN --run act_s1_12k=/work/runs3/act_s1_12k \
  --run causal_ps=/work/runs3/causal_ps --graphs 3 --workers 1 --out $OUT
for scene in distractors clean; do
  extra=(); [ $scene = clean ] && extra=(--ood-log /work/main/results/round4/ood_log.jsonl --why \
    "layout check of the frozen cpu preset (issue 11 item 5): ACT seed 0, 12,000 steps (the study's act_s0), best; drop = distractors minus clean transfer on dev seeds 100000-100049")
  nice -n 10 $CA eval --ckpt $RUN --scene $scene --episodes 50 --seed-start 100000 --workers 1 --videos 0 \
    --out $RUN/dev_final/$scene "${extra[@]}" && cp $RUN/dev_final/$scene/summary.json $OUT/layout/act_s0_12k_$scene.json
done
echo DEV CHECK DONE
