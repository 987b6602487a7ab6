#!/bin/bash
# The study at today's defaults (K = 3 motion modes in rescoring, MRSA M = 32), fourth session (2026-12-22):
# code frozen at 29ae6ea in /tmp/study_code (git worktree add /tmp/study_code 29ae6ea); run from /work/main.
# Started with 50 test episodes per family and the ablations; restarted after seed 0 (its 50 per family took 7 min)
# with 100 per family and the main pair only, so that three training seeds x 100 fit this session.
# Resumable: rerun the same command; a finished model, evaluation or episode is never redone.
set -e
cd /work/main
export SDL_VIDEODRIVER=offscreen OMP_NUM_THREADS=1 PYTHONPATH=/tmp/study_code
[ -f runs/study/world/.recorded ] || { .venv/bin/gamead record --family all --scenes 88 --keyframes 30 --seed 0 --workers 2 --out runs/study/world && touch runs/study/world/.recorded; }
exec .venv/bin/gamead study --data runs/study/world --out runs/study --results results --steps 3000 --chunk 250 \
    --variants gamead baseline --main-seeds 0 1 2 --other-seeds 0 \
    --main-episodes 100 --other-episodes 50 --norescore-episodes 20 --val-episodes 0 "$@"
