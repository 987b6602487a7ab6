"""Train study choice variants at a training seed with the study's own train task (frozen code on PYTHONPATH)."""
import json, sys, time
from gamead.study.plan import StudyConfig, Task
from gamead.study.tasks import run_task

variant, seed = sys.argv[1], int(sys.argv[2])
cfg = StudyConfig(data="runs/study/world", out="runs/study", results="results/study_crowd", steps=3000, chunk=250,
                  variants=("gamead", "baseline", variant) if variant not in ("gamead", "baseline") else ("gamead", "baseline"),
                  main_seeds=(0, 1, 2), other_seeds=(0, 1, 2))
t0 = time.time()
row = run_task(cfg, Task("train", variant, seed))
row["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S")
with open("runs/mrsa/timings.jsonl", "a") as f:
    f.write(json.dumps(row) + "\n")
print(row)
