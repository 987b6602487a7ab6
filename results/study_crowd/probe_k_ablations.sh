#!/bin/bash
# The three ablations (seed 0) at rescore_motion_modes = 3 on the study's test seeds 40000-40049 (50 per family, as
# the study drove them at K = 1); code = ccdfe33 + probe_k_code.patch, two runs at a time (k3_drive.sh).
exec bash "$(dirname "$0")/k3_drive.sh" test 0 no_spa no_mrsa no_rces
