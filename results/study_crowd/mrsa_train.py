"""Train a study variant at a training seed with the study's own train task (the frozen code on PYTHONPATH).

usage (from /work/main): PYTHONPATH=/tmp/study_code .venv/bin/python results/study_crowd/mrsa_train.py VARIANT SEED
"""

import json
import sys
import time
from pathlib import Path

from gamead.study.plan import VARIANTS, StudyConfig, Task, Variant
from gamead.study.tasks import run_task

# Variants added after the frozen code (ccdfe33), defined as main's gamead/study/plan.py defines them.
EXTRA = {
    "cv_motion": (("modules__mrsa__cv_motion", True),),
    "top_m_32": (("modules__mrsa__top_m", 32),),
    # the ablations of today's GameAD (M = 32), which the frozen code's no_spa / no_rces are not (they keep M = 8)
    "no_spa_m32": (("modules__spa", None), ("modules__mrsa__top_m", 32)),
    "no_rces_m32": (("modules__rces", None), ("modules__mrsa__top_m", 32)),
}
for name, changes in EXTRA.items():
    VARIANTS.setdefault(name, Variant(name, changes, "choice", name))

variant, seed = sys.argv[1], int(sys.argv[2])
cfg = StudyConfig(
    data="runs/study/world",
    out="runs/study",
    results="results/study_crowd",
    steps=3000,
    chunk=250,
    variants=tuple(dict.fromkeys(("gamead", "baseline", variant))),
    main_seeds=(0, 1, 2),
    other_seeds=(0, 1, 2),
)
row = run_task(cfg, Task("train", variant, seed))
row["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S")
timings = Path("runs/mrsa/timings.jsonl")
timings.parent.mkdir(parents=True, exist_ok=True)
with open(timings, "a") as f:
    f.write(json.dumps(row) + "\n")
print(row)
