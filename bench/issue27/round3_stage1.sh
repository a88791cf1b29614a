#!/bin/bash
# Issue 27 round 3, stage 1 (docs/journal/causal_act_image_site.md): the 3,000-step image-site fine-tune from the
# study ACT of seed S (round 2 D's graphs).   bash bench/issue27/round3_stage1.sh S [OUT_PARENT]
S=$1
cd "$(dirname "$0")/../.."
OMP_WAIT_POLICY=PASSIVE PYTHONPATH=$PWD/src /work/main/.venv/bin/causal-act train --data /work/study_ft/data/distractors \
  --policy causal-act --preset cpu --seed $S --threads 1 --precision fp32 --init-from /work/study_ft/runs/act_s$S/best \
  --steps 3000 --set graph_site=image --set graph_granularity=token --set graph_encoding=add --set graph_p=0.5 \
  --out ${2:-/work/r3}/ft3k_s$S
