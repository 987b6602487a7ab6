#!/bin/bash
# The beta sweep and the whole-matrix normalisation reading of issue 12 (Part 1 point 4) on the study's world, sixth
# session (2026-12-23): MRSA beta 0, 0.5 and 1 (GameAD's default is beta 2) and the per-sample (modes x agents)
# normalisation, each trained at seed 0 exactly as the study trains, then driven on the VALIDATION episode seeds
# (30000-30024, 25 per family) beside GameAD's defaults. The study's choice rule (report.py) picks the default on
# these alone; no candidate drives the test seeds here (--other-episodes 0). Same frozen code and runs/study as
# results/study_launch.sh and results/study_ablations/launch.sh (git worktree add /tmp/study_code 29ae6ea), so
# GameAD's and the baseline's models and test episodes are reused, not redone.
# Run on 2026-12-23 as `bash results/study_choice/launch.sh --stop-after 95`, stopped after beta_0's and beta_0.5's
# trainings (they took 44 min each under load), then `... --variants gamead baseline beta_0 beta_0.5 --stop-after 40`
# (their validation episodes) and `... --variants gamead baseline beta_0 --other-episodes 50 --stop-after 20` (the
# validation choice, beta_0, on the test seeds). beta_1 and norm_per_sample are not trained yet: rerun this script
# (add --other-episodes 50 to keep beta_0's test episodes in the report; nothing already driven is redone).
exec bash results/study_launch.sh --variants gamead baseline beta_0 beta_0.5 beta_1 norm_per_sample --main-seeds 0 \
    --main-episodes 50 --other-episodes 0 --val-episodes 25 --results results/study_choice "$@"
