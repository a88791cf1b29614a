#!/bin/bash
# Session 7 dev-seed candidates for Causal-ACT, from the fixed worktree /work/wt_s7 (commit 096a0a3).
# Rerun with RESUME=--resume to continue killed runs from RUN/last.
cd /work/wt_s7
export PYTHONPATH=/work/wt_s7/src OMP_WAIT_POLICY=PASSIVE OMP_NUM_THREADS=1
DATA=/work/main/data/distractors_120x160
run() { name=$1; shift; setsid nohup /work/main/.venv/bin/causal-act train --data $DATA --preset cpu --threads 1 --out /work/runs3/$name "$@" $RESUME >> /work/runs3/$name.log 2>&1 & }
case "$1" in
  long) run causal_long --policy causal_act --seed 0 --steps 12000 --snapshots 3000 6000 9000 ;;
  ps) run causal_ps --policy causal_act --seed 0 --steps 12000 --snapshots 3000 6000 9000 --set graph_sampling=per_sample ;;
  act1) run act_s1_12k --policy act --seed 1 --steps 12000 --snapshots 3000 6000 9000 ;;
  *) echo "usage: launch.sh long|..." ;;
esac
