#!/bin/bash
# Drive study models at rescore_motion_modes = 3 (the default since d5e2f1c) with the study's frozen code plus the K
# option (ccdfe33 + probe_k_code.patch in /tmp/probe_k): each model's K = 3 checkpoint is derived from the study's
# (runs/study/models/VARIANT-seedS, weights untouched), then driven on the split's episode seeds, two runs at a time.
# A rerun drives only the episodes not yet driven. JOBS=N runs N at a time (default 2); EPISODES=N per family.
#   val:  seeds 30000-30024, 25 per family, into runs/probe_k/val
#   test: seeds 40000-40049, 50 per family, into runs/probe_k/test (the study's test seeds)
# usage: k3_drive.sh val|test SEED VARIANT...
set -e
split=$1; seed=$2; shift 2
case $split in
  val) first=30000; episodes=${EPISODES:-25};;
  test) first=40000; episodes=${EPISODES:-50};;
  *) echo "k3_drive.sh: error: split must be val or test, got '$split'" >&2; exit 2;;
esac
cd /tmp/probe_k
export SDL_VIDEODRIVER=offscreen OMP_NUM_THREADS=1 PYTHONPATH=/tmp/probe_k
/work/main/.venv/bin/python - "$seed" "$@" <<'PY'
import sys
from pathlib import Path
sys.path.insert(0, "bench")
from inference_probe import derive
seed = sys.argv[1]
for v in sys.argv[2:]:
    print(derive(Path(f"/work/main/runs/study/models/{v}-seed{seed}/checkpoint.pt"), "k3",
                 {"planner.rescore_motion_modes": 3}, Path(f"/work/main/runs/probe_k/{v}")))
PY
for variant in "$@"; do for family in city highway intersection merge roundabout; do
  echo "$variant-seed${seed} $variant $family"
done; done | xargs -P "${JOBS:-2}" -n 3 sh -c "/work/main/.venv/bin/python -m gamead closed-loop --planner /work/main/runs/probe_k/\$1/models/\$0__k3/checkpoint.pt --family \$2 --episodes $episodes --seed $first --ego pid --out /work/main/runs/probe_k/$split > /work/main/runs/probe_k/${split}_\$0_\$2.log 2>&1"
