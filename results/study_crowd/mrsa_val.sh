#!/bin/bash
# MRSA candidates (issue 12 Part 1 points 4-5), each trained by the study's own train task at ccdfe33
# (mrsa_train.py), driven at K = 3 on validation seeds 30000-30024 (25 per family), the seeds GameAD, the baseline and
# GameAD without MRSA were driven on at K = 3. usage: mrsa_val.sh VARIANT... (training seed 0)
exec bash "$(dirname "$0")/k3_drive.sh" val 0 "$@"
