#!/bin/bash
# Issue 14: the study on the frozen cpu preset (12,000 steps; docs/journal/cpu_preset.md section 8), run from a fixed
# worktree of the freeze commit so that work on main cannot change a running job. Small outputs go straight to
# main's results/cpu (committed as they come), big ones (datasets, checkpoints, rollouts) to /work/study_cpu.
# Rerun this script to resume: finished stages (results/cpu/stages/*.json) are skipped and a killed training
# continues from RUN/last.
#
# The third round's 12,000-step runs (docs/journal/cpu_preset.md section 7: Causal-ACT seed 0 with per-sample graphs,
# ACT seed 1) trained with exactly the frozen preset's configuration (policy config, schedule, seed) on the
# same demonstrations (the study's recording of distractors seeds 0-49 equals data/distractors_120x160,
# checked episode by episode), so they are copied in instead of trained again; the study's train stage then
# finds them finished. Everything else the study trains itself.
#
# JOBS=1 runs one stage at a time on both cores (2 threads, OpenMP's default spin-wait): each training is then
# "one training of the preset on this 2-core machine", the figure issue 11 times; JOBS=2 (default) runs two
# one-thread stages side by side with OMP_WAIT_POLICY=PASSIVE, 1.36-1.44x the aggregate samples/s
# (docs/study.md, bench/parallel_training.py).
#
# The row outside the paper's tables (Causal-ACT with graph_encoding=none, seed 0) runs only when named:
#   bash bench/study_cpu/launch.sh --only act causal random full dr0 drinf dr6 dr3 mask
set -e
JOBS=${JOBS:-2}
WT=${WT:-/work/wt_study}; WORK=${WORK:-/work/study_cpu}; OUT=${OUT:-/work/main/results/cpu}
[ -d $WT ] || git -C /work/main worktree add --detach $WT HEAD  # a fresh machine: the worktree of main's HEAD
mkdir -p $WORK/runs $WORK/data
[ -d $WORK/data/distractors ] || [ ! -d /work/main/data/distractors_120x160 ] || cp -a /work/main/data/distractors_120x160 $WORK/data/distractors
for pair in causal_s0:causal_ps act_s1:act_s1_12k; do
  dst=${pair%%:*}; src=/work/runs3/${pair##*:}
  [ -d $WORK/runs/$dst ] || [ ! -d $src ] || cp -a $src $WORK/runs/$dst
done
cd $WT
export PYTHONPATH=$WT/src
[ "$JOBS" -gt 1 ] && export OMP_WAIT_POLICY=PASSIVE
setsid nohup /work/main/.venv/bin/causal-act reproduce --preset cpu --seeds 0 1 2 --out $OUT --work $WORK \
  --jobs $JOBS "$@" >> $WORK/reproduce.log 2>&1 &
echo "started: tail -f $WORK/reproduce.log"
