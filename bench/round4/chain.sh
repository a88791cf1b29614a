#!/bin/bash
# Gives ACT seed 1 (20k) the core that ACT seed 0 frees: waits for act_s0_20k/summary.json, then launches act1.
# Rerun after a restart: it resumes act_s1_20k if it was started, and does nothing once it is finished.
R=/work/runs4
until [ -f $R/act_s0_20k/summary.json ]; do sleep 120; done
if [ ! -f $R/act_s1_20k/summary.json ]; then
  if [ -f $R/act_s1_20k/last/config.json ]; then RESUME=--resume $R/launch.sh act1; else $R/launch.sh act1; fi
fi
echo CHAIN DONE
