"""bench/rescore_probe.py's summary on hand-made frames (known values) and its empty-input case."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
from rescore_probe import summarise


def _frames(gt, flag, raw, chosen, ade):
    return {"gt": np.asarray(gt, bool), "flag": np.asarray(flag, bool), "raw": np.asarray(raw),
            "chosen": np.asarray(chosen), "ade": np.asarray(ade, float)}  # fmt: skip


def test_known_values():
    # frame 0: modes 0 and 1 GT-collide, rescoring flags 0 and 2, the raw best (0) collides, the chosen (1) too;
    # frame 1: nothing collides, nothing flagged; frame 2: every mode collides and is flagged.
    r = summarise(_frames(
        gt=[[1, 1, 0], [0, 0, 0], [1, 1, 1]],
        flag=[[1, 0, 1], [0, 0, 0], [1, 1, 1]],
        raw=[0, 2, 1], chosen=[1, 2, 1], ade=[[3.0, 2], [0.0, 0], [6.0, 4]],
    ))  # fmt: skip
    assert r["frames"] == 3
    assert math.isclose(r["modes_colliding"], 5 / 3)
    assert math.isclose(r["safe_option"], 2 / 3)
    assert math.isclose(r["top_raw_collides"], 2 / 3)  # frames 0 and 2
    assert math.isclose(r["chosen_collides"], 2 / 3)
    assert math.isclose(r["flag_recall"], 4 / 5)  # of the 5 colliding modes (frame 0: 0, 1; frame 2: all) 4 are flagged
    assert math.isclose(r["flag_precision"], 4 / 5)  # of 5 flags, frame 0's mode 2 is wrong
    assert math.isclose(r["all_flagged"], 1 / 3)
    assert math.isclose(r["motion_ade"], 9.0 / 6)  # summed over agent-steps, not averaged per frame


def test_no_frames_and_no_denominators():
    assert summarise(_frames(np.zeros((0, 6)), np.zeros((0, 6)), [], [], np.zeros((0, 2)))) == {"frames": 0}
    r = summarise(_frames([[0, 0]], [[0, 0]], [0], [0], [[0.0, 0]]))
    assert r["chosen_collides"] == 0.0 and r["all_flagged"] == 0.0
    assert math.isnan(r["flag_recall"]) and math.isnan(r["flag_precision"]) and math.isnan(r["motion_ade"])
