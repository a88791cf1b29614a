#!/bin/bash
# Session 8, fourth round: a 20,000-step cpu schedule (same shape: cosine, 500 warm-up steps, floor 5%), from the
# fixed worktree /work/wt_s8 (commit 4d82aa6). Rerun with RESUME=--resume to continue killed runs from RUN/last.
cd /work/wt_s8
export PYTHONPATH=/work/wt_s8/src OMP_WAIT_POLICY=PASSIVE OMP_NUM_THREADS=1
DATA=/work/main/data/distractors_120x160
run() { name=$1; shift; setsid nohup /work/main/.venv/bin/causal-act train --data $DATA --preset cpu --threads 1 --out /work/runs4/$name "$@" $RESUME >> /work/runs4/$name.log 2>&1 & }
SNAP="--steps 20000 --snapshots 4000 8000 12000 16000"
case "$1" in
  causal) run causal_ps20k --policy causal_act --seed 0 $SNAP --set graph_sampling=per_sample ;;
  act0) run act_s0_20k --policy act --seed 0 $SNAP ;;
  act1) run act_s1_20k --policy act --seed 1 $SNAP ;;
  *) echo "usage: launch.sh causal|act0|act1" ;;
esac
