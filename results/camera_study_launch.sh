#!/bin/bash
# The camera study of issue 14 (gamead camera-study), sized for 2 cores, in parts of a session each:
# seed 0's three stage-1 models (1500 steps each; 2000 did not fit a session beside the recording), then seed 0's
# planning (stage 2 of camera GameAD and its baseline, 1500 steps, their object twins, open loop, 100 closed-loop
# intersection episodes each from seed 40000), then seed 1. Each part: rerun this script (with --stop-after M).
# Measured 2026-12-23 (bench/camera_profile.py, tiny-camera stage 1, batch 2, one thread, nothing else running):
# 1.18 s per training step at 176 x 64 from a store (1.69 samples/s; the backbone's forward 22 %, backward + step
# 66 %, data 0.6 %), 4.31 s at 352 x 128 (0.46 samples/s). So 2000 steps take about 40 min of one core at 176 x 64
# (2.4 h at 352 x 128). Recording measured 2026-12-23: about 9-11 s per scene with cameras on one loaded core.
# Code frozen like the object study's. Seventh session (2026-12-23): git worktree add /tmp/cam_code2 36a0c51, the
# recording finished from the 22 scenes the sixth session left (same world code), then seed 0 with three workers:
#   PYTHONPATH=/tmp/cam_code2 bash results/camera_study_launch.sh --seeds 0 --workers 3 --stop-after M
# Closed loop from images, measured 2026-12-23: a tiny-camera planner at 176 x 64 (1 training step; speed does not
# depend on training) drove 2 intersection episodes at 1.03 and 1.16 s per keyframe on one core beside two training
# processes (world step, six cameras rendered, the model), so 100 episodes take about 50 min per camera planner.
# 50 scenes per family x 5 families: 40 train (200), 2 validation (10), 8 test (40) per family.
# Eighth session (2026-12-23): the first attempt (results/camera_study_v1/README.md) trained detection on boxes up to
# 435 m away and learned none; a14dfd0 fixed the targets. Rerun from that commit into runs/camera2 (the same store):
#   git worktree add /tmp/cam_code3 a14dfd0
#   PYTHONPATH=/tmp/cam_code3 bash results/camera_study_launch.sh --seeds 0 1 --plan-steps 0 --workers 2 --stop-after M
# (stage 1 of both seeds first, for the RTA table; planning afterwards without --plan-steps 0 finds stage 1 done).
# Measured that way (two workers, nice 5): each training 2218 s alone in pairs (2616-2621 s for the first pair, beside
# a 12-minute probe), each test evaluation 200-218 s; stage 1 of both seeds took 2 h 12 min (22:58-01:10).
# Next part (planning of both seeds, seed 0 first; estimated from the closed-loop keyframe time above at about 4 h
# of 2 cores, so two sessions):
#   PYTHONPATH=/tmp/cam_code3 bash results/camera_study_launch.sh --seeds 0 1 --workers 2 --stop-after M
# Ninth session (2026-12-24), that command with --stop-after 140 (01:44-): seed 0's camera stage 2 resumed from step
# 300 (1377-1385 s for the last 1200 steps, paired), each open-loop test 206-208 s, the camera drives 818 and 938 s
# for 100 episodes (about 505 ms per keyframe, two at once), the object twins 87-101 s of training, 9-13 s of test
# and under 8 min of driving; seed 1's camera stage 2 took 2350-2414 s for 1500 steps (beside a 1-thread probe).
# Resumable within a session: rerun the same command; runs/ does not survive sessions, so commit results/ as parts end.
set -e
cd /work/main
export SDL_VIDEODRIVER=offscreen OMP_NUM_THREADS=1
[ -f runs/camera/world/.recorded ] || { .venv/bin/gamead record --family all --scenes 50 --keyframes 30 --seed 0 \
    --cameras --resolution 176 64 --workers 2 --out runs/camera/world && touch runs/camera/world/.recorded; }
exec .venv/bin/gamead camera-study --data runs/camera/world --out runs/camera2 --results results \
    --train-per-family 40 --val-per-family 2 --steps 1500 --chunk 250 --seeds 0 1 \
    --plan-steps 1500 --family intersection --episodes 100 --episode-seed 40000 "$@"
