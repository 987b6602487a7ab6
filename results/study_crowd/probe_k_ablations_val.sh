#!/bin/bash
# The three ablations (seed 0) at rescore_motion_modes = 3 on validation seeds 30000-30024 (25 per family), to check
# the test-seed lead (GameAD without MRSA below the baseline) on seeds it was not found on (k3_drive.sh).
exec bash "$(dirname "$0")/k3_drive.sh" val 0 no_mrsa no_spa no_rces
