#!/bin/bash
# Follows the trainings of launch.sh (fourth round): dev-seed learning curves as snapshots appear (3 random graphs
# x 50 episodes per Causal-ACT point, seeds 100000-100049 of distractors), with the 12k runs of round 3 beside them;
# once causal_ps20k is finished, its search (50 iterations, search seeds) and its dev-seed evaluation under g*.
# Every step resumes when rerun. Runs niced, one worker, so the trainings keep their cores.
cd /work/wt_s8
export PYTHONPATH=/work/wt_s8/src OMP_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE
PY=/work/main/.venv/bin/python; CA=/work/main/.venv/bin/causal-act; R=/work/runs4; OUT=/work/main/results/round4
RUNS="causal_ps20k act_s0_20k act_s1_20k"
while true; do
  args="--run causal_ps=/work/runs3/causal_ps --run act_s1_12k=/work/runs3/act_s1_12k"; finished=0
  for r in $RUNS; do
    [ -d $R/$r/snapshots ] && [ -n "$(ls $R/$r/snapshots)" ] && args="$args --run $r=$R/$r"
    [ -f $R/$r/summary.json ] && finished=$((finished + 1))
  done
  nice -n 10 $PY bench/dev_curves.py $args --graphs 3 --workers 1 --out $OUT
  r=causal_ps20k
  if [ -f $R/$r/summary.json ]; then
    [ -f $R/$r.search.done ] || { nice -n 10 $CA search --ckpt $R/$r --iterations 50 --workers 1 && touch $R/$r.search.done; }
    [ -f $R/$r.devbest.done ] || { nice -n 10 $CA eval --ckpt $R/$r --scene distractors --episodes 50 --seed-start 100000 \
        --workers 1 --videos 0 --graph best --out $R/$r/dev_final/distractors_best && touch $R/$r.devbest.done; }
  fi
  [ $finished = 3 ] && break
  sleep 300
done
echo POST DONE
