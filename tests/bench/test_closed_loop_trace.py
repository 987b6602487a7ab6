"""bench/closed_loop_trace.py's per-keyframe summary on hand-made traces (known values) and its empty-input case."""

from __future__ import annotations

import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
from closed_loop_trace import ending, summarise


def _episode(flags, raw, chosen, collision=0.0):
    return {"seed": 0, "collision": collision, "flags": flags, "raw": raw, "chosen": chosen,
            "speed": [2.0] * len(raw)}  # fmt: skip


def test_known_values():
    clean = _episode(flags=[[0, 0], [1, 0], [0, 0]], raw=[0, 0, 1], chosen=[0, 1, 1])
    crash = _episode(flags=[[0, 0], [1, 1]], raw=[1, 1], chosen=[1, 1], collision=1.0)
    r = summarise([clean, crash])
    assert r["keyframes"] == 5 and r["collisions"] == 1
    assert math.isclose(r["any_flagged"], 2 / 5)
    assert math.isclose(r["all_flagged"], 1 / 5)
    assert math.isclose(r["override"], 1 / 5)  # clean's second keyframe: raw 0, chosen 1
    assert math.isclose(r["flip"], 1 / 3)  # 3 transitions (2 + 1), one change
    assert r["collision_endings"] == {"none flagged": 0, "some flagged": 0, "all flagged": 1}
    assert math.isclose(r["speed"], 2.0)


def test_endings():
    assert ending(_episode([[0, 1]], [0], [0])) is None  # no collision
    assert ending(_episode([[0, 0]], [0], [0], 1.0)) == "none flagged"
    assert ending(_episode([[0, 1]], [0], [0], 1.0)) == "some flagged"
    assert ending(_episode([], [], [], 1.0)) is None  # collided before its first plan


def test_no_keyframes():
    assert summarise([]) == {"episodes": 0, "keyframes": 0}


def test_an_episode_without_keyframes_counts_no_transitions():
    # one that collided before its first plan: no keyframe, so it adds neither keyframes nor transitions
    clean = _episode(flags=[[0, 0], [1, 0], [0, 0]], raw=[0, 0, 1], chosen=[0, 1, 1])
    early = _episode(flags=[], raw=[], chosen=[], collision=1.0)
    r = summarise([clean, early])
    assert r["episodes"] == 2 and r["keyframes"] == 3 and r["collisions"] == 1
    assert math.isclose(r["flip"], 1 / 2)  # clean's 2 transitions, one change
    assert r["collision_endings"] == {"none flagged": 0, "some flagged": 0, "all flagged": 0}
