#!/bin/bash
# MRSA candidates (issue 12 Part 1 points 4-5), each trained by the study's own train task at ccdfe33
# (results/study_crowd/mrsa_train.py), driven at rescore_motion_modes = 3 on validation seeds 30000-30024 (25 per family), the seeds
# GameAD, the baseline and GameAD without MRSA were driven on at K = 3; code = ccdfe33 + probe_k_code.patch.
# usage: mrsa_val.sh VARIANT [SEED]
set -e
variant=$1; seed=${2:-0}
cd /tmp/probe_k
export SDL_VIDEODRIVER=offscreen OMP_NUM_THREADS=1 PYTHONPATH=/tmp/probe_k
/work/main/.venv/bin/python - "$variant" "$seed" <<'PY'
import sys
from pathlib import Path
sys.path.insert(0, "bench")
from inference_probe import derive
v, s = sys.argv[1], sys.argv[2]
print(derive(Path(f"/work/main/runs/study/models/{v}-seed{s}/checkpoint.pt"), "k3",
             {"planner.rescore_motion_modes": 3}, Path(f"/work/main/runs/probe_k/{v}")))
PY
for family in city highway intersection merge roundabout; do echo "$family"; done | xargs -P 2 -n 1 sh -c \
  "/work/main/.venv/bin/python -m gamead closed-loop --planner /work/main/runs/probe_k/$variant/models/$variant-seed${seed}__k3/checkpoint.pt --family \$0 --episodes 25 --seed 30000 --ego pid --out /work/main/runs/probe_k/val > /work/main/runs/probe_k/val_${variant}-seed${seed}_\$0.log 2>&1"
