#!/bin/bash
# Test seeds 40000-40059 (the study's), GameAD and the baseline (seed 0) with rescore_motion_modes = 3, two runs at a
# time; code = ccdfe33 + probe_k_code.patch. Paired afterwards with the study's own test episodes (K = 1).
cd /tmp/probe_k
export SDL_VIDEODRIVER=offscreen OMP_NUM_THREADS=1 PYTHONPATH=/tmp/probe_k
for model in gamead baseline; do for family in city highway intersection merge roundabout; do
  echo "$model $family"
done; done | xargs -P 2 -n 2 sh -c '/work/main/.venv/bin/python -m gamead closed-loop --planner /work/main/runs/probe_k/$0/models/$0-seed0__k3/checkpoint.pt --family $1 --episodes 60 --seed 40000 --ego pid --out /work/main/runs/probe_k/test > /work/main/runs/probe_k/test_$0_$1.log 2>&1'
