#!/bin/bash
# MRSA candidates (issue 12 Part 1 points 4-5), each trained by the study's own train task at ccdfe33
# (results/study_crowd/mrsa_train.py), driven at rescore_motion_modes = 3 on validation seeds 30000-30024 (25 per
# family), the seeds GameAD, the baseline and GameAD without MRSA were driven on at K = 3; code = ccdfe33 +
# probe_k_code.patch; two runs at a time. A rerun drives only the episodes not yet driven.
# usage: mrsa_val.sh VARIANT... (training seed 0)
set -e
cd /tmp/probe_k
export SDL_VIDEODRIVER=offscreen OMP_NUM_THREADS=1 PYTHONPATH=/tmp/probe_k
/work/main/.venv/bin/python - "$@" <<'PY'
import sys
from pathlib import Path
sys.path.insert(0, "bench")
from inference_probe import derive
for v in sys.argv[1:]:
    print(derive(Path(f"/work/main/runs/study/models/{v}-seed0/checkpoint.pt"), "k3",
                 {"planner.rescore_motion_modes": 3}, Path(f"/work/main/runs/probe_k/{v}")))
PY
for variant in "$@"; do for family in city highway intersection merge roundabout; do
  echo "$variant $family"
done; done | xargs -P 2 -n 2 sh -c '/work/main/.venv/bin/python -m gamead closed-loop --planner /work/main/runs/probe_k/$0/models/$0-seed0__k3/checkpoint.pt --family $1 --episodes 25 --seed 30000 --ego pid --out /work/main/runs/probe_k/val > /work/main/runs/probe_k/val_$0_$1.log 2>&1'
