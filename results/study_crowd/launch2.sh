#!/bin/bash
# Part 2 of the crowded-world study (2026-12-21, second session): rescoring-off closed loop for the main pair and the
# three ablations at training seed 0, same frozen code (ccdfe33) and data; run from /work/main
exec bash runs/study/launch.sh --variants gamead baseline no_spa no_mrsa no_rces --norescore-episodes 30 --stop-after 130 "$@"
