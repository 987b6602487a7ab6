#!/bin/bash
# Closed-loop check of rescore_motion_modes = 3 (chosen on validation scenes, open loop) on validation episode seeds
# 30000-30024, GameAD and the baseline (seed 0), each paired with itself as trained; code = ccdfe33 + probe_k_code.patch
set -e
cd /tmp/probe_k
export SDL_VIDEODRIVER=offscreen OMP_NUM_THREADS=1 PYTHONPATH=/tmp/probe_k
for family in city highway intersection merge roundabout; do
  for model in gamead baseline; do
    /work/main/.venv/bin/python bench/inference_probe.py --checkpoints /work/main/runs/study/models/$model-seed0/checkpoint.pt \
      --family $family --episodes 25 --seed 30000 --workers 2 --out /work/main/runs/probe_k/$model \
      --results /work/main/runs/probe_k/$model-$family --override k3:planner.rescore_motion_modes=3
  done
done
