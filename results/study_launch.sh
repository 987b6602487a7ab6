#!/bin/bash
# The study at today's defaults (K = 3 motion modes in rescoring, MRSA M = 32), fourth session (2026-12-22):
# code frozen at 29ae6ea in /tmp/study_code (git worktree add /tmp/study_code 29ae6ea); run from /work/main.
# Resumable: rerun the same command; a finished model, evaluation or episode is never redone.
set -e
cd /work/main
export SDL_VIDEODRIVER=offscreen OMP_NUM_THREADS=1 PYTHONPATH=/tmp/study_code
[ -f runs/study/world/.recorded ] || { .venv/bin/gamead record --family all --scenes 88 --keyframes 30 --seed 0 --workers 2 --out runs/study/world && touch runs/study/world/.recorded; }
exec .venv/bin/gamead study --data runs/study/world --out runs/study --results results --steps 3000 --chunk 250 \
    --variants gamead baseline no_spa no_mrsa no_rces --main-seeds 0 1 2 --other-seeds 0 \
    --main-episodes 50 --other-episodes 25 --norescore-episodes 20 --val-episodes 0 "$@"
