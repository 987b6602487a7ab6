#!/bin/bash
# The three ablations (seed 0) at rescore_motion_modes = 3 on the study's test seeds 40000-40049 (50 per family, as
# the study drove them at K = 1); code = ccdfe33 + probe_k_code.patch; two runs at a time.
cd /tmp/probe_k
export SDL_VIDEODRIVER=offscreen OMP_NUM_THREADS=1 PYTHONPATH=/tmp/probe_k
/work/main/.venv/bin/python - <<'PY'
import sys
from pathlib import Path
sys.path.insert(0, "bench")
from inference_probe import derive
for v in ("no_spa", "no_mrsa", "no_rces"):
    print(derive(Path(f"/work/main/runs/study/models/{v}-seed0/checkpoint.pt"), "k3",
                 {"planner.rescore_motion_modes": 3}, Path(f"/work/main/runs/probe_k/{v}")))
PY
for model in no_spa no_mrsa no_rces; do for family in city highway intersection merge roundabout; do
  echo "$model $family"
done; done | xargs -P 2 -n 2 sh -c '/work/main/.venv/bin/python -m gamead closed-loop --planner /work/main/runs/probe_k/$0/models/$0-seed0__k3/checkpoint.pt --family $1 --episodes 50 --seed 40000 --ego pid --out /work/main/runs/probe_k/test > /work/main/runs/probe_k/test_$0_$1.log 2>&1'
