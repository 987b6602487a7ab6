#!/bin/bash
# The ablations at today's defaults on the study's world (fifth session, 2026-12-23): training seed 0 of GameAD, the
# baseline and GameAD without each of SPA, MRSA and RCES, 50 test episodes per family each (seeds 40000-40049, the
# first half of results/study.md's seed-0 episodes), code frozen at 29ae6ea like results/study.md
# (git worktree add /tmp/study_code 29ae6ea); run from /work/main. It shares runs/study with results/study_launch.sh
# (same world, same keys), so a model or episode either of them finished is never redone.
# Run on 2026-12-23 as `bash results/study_ablations/launch.sh --stop-after 140` (recording 29 min 52 s, the two
# main trainings), then stopped by hand after the first three closed-loop tasks and restarted as
# `bash results/study_ablations/launch.sh --norescore-episodes 0 --stop-after 78` so that the ablations fit the
# session (the rescoring-off episodes were left out); stopped again during the ablation trainings and restarted as
# `bash results/study_ablations/launch.sh --norescore-episodes 0 --variants gamead baseline no_spa no_mrsa
# --stop-after 41`: RCES's ablation did not fit that session. The sixth session (same day, runs/study kept) ran
# `bash results/study_ablations/launch.sh --stop-after 100`: it trained and drove no_rces and drove the rescoring-off
# episodes (20 per family) of GameAD and the baseline; everything else was found done.
exec bash results/study_launch.sh --variants gamead baseline no_spa no_mrsa no_rces --main-seeds 0 \
    --main-episodes 50 --other-episodes 50 --results results/study_ablations "$@"
