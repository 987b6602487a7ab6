#!/bin/bash
# The three ablations (seed 0) at rescore_motion_modes = 3 on validation seeds 30000-30024 (25 per family), to check
# the test-seed lead (GameAD without MRSA below the baseline) on seeds it was not found on; code = ccdfe33 + patch.
cd /tmp/probe_k
export SDL_VIDEODRIVER=offscreen OMP_NUM_THREADS=1 PYTHONPATH=/tmp/probe_k
for model in no_mrsa no_spa no_rces; do for family in city highway intersection merge roundabout; do
  echo "$model $family"
done; done | xargs -P 2 -n 2 sh -c '/work/main/.venv/bin/python -m gamead closed-loop --planner /work/main/runs/probe_k/$0/models/$0-seed0__k3/checkpoint.pt --family $1 --episodes 25 --seed 30000 --ego pid --out /work/main/runs/probe_k/val > /work/main/runs/probe_k/val_$0_$1.log 2>&1'
