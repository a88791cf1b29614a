#!/bin/bash
# Follows the trainings of launch.sh: dev-seed learning curves as snapshots appear (3 random graphs x 50
# episodes per point, seeds 100000-100049 of distractors); as each run finishes, the search (50 iterations,
# search seeds) and the dev-seed evaluation under g*. Every step resumes when rerun.
cd /work/wt_s7
export PYTHONPATH=/work/wt_s7/src OMP_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE
PY=/work/main/.venv/bin/python; CA=/work/main/.venv/bin/causal-act; R=/work/runs3; OUT=/work/main/results/causal_candidates
RUNS="causal_ps act_s1_12k"  # causal_long: stopped at ~2250 steps (resume: launch.sh long with RESUME=--resume)
while true; do
  args="--run causal_s0=/work/runs2/causal_s0 --run act_s1=/work/runs2/act_s1"; finished=0
  for r in $RUNS; do
    [ -d $R/$r/snapshots ] && [ -n "$(ls $R/$r/snapshots)" ] && args="$args --run $r=$R/$r"
    [ -f $R/$r/summary.json ] && finished=$((finished + 1))
  done
  $PY bench/dev_curves.py $args --graphs 3 --workers 1 --out $OUT
  for r in causal_ps; do
    if [ -f $R/$r/summary.json ]; then
      [ -f $R/$r.search.done ] || { $CA search --ckpt $R/$r --iterations 50 --workers 2 && touch $R/$r.search.done; }
      [ -f $R/$r.devbest.done ] || { $CA eval --ckpt $R/$r --scene distractors --episodes 50 --seed-start 100000 \
          --workers 2 --videos 0 --graph best --out $R/$r/dev_final/distractors_best && touch $R/$r.devbest.done; }
    fi
  done
  [ $finished = 2 ] && break
  sleep 120
done
echo POST DONE
