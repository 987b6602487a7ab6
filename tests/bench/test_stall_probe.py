"""bench/stall_probe.py: what stands in front of a standing ego, on hand-made keyframes, and the paired seeds where
only one planner times out."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
from stall_probe import KINDS, keyframe_kind, only_one_times_out, summarise


def _boxes(*xy):
    boxes = np.zeros((len(xy), 7))
    boxes[:, :2] = np.asarray(xy, float).reshape(-1, 2)
    return boxes


def test_keyframe_kinds() -> None:
    still = np.zeros((1, 2))
    assert keyframe_kind(_boxes((8.0, 0.5)), still, ["car"]) == "queued"
    assert keyframe_kind(_boxes((-8.0, 0.0)), still, ["car"]) == "clear"  # behind the ego
    assert keyframe_kind(_boxes((8.0, 4.0)), np.array([[0.0, -2.0]]), ["car"]) == "crossing"  # moves across
    assert keyframe_kind(_boxes((8.0, 4.0)), still, ["car"]) == "clear"  # parked beside the lane
    assert keyframe_kind(_boxes((15.0, -5.0)), still, ["pedestrian"]) == "crossing"  # a pedestrian at the kerb
    assert keyframe_kind(_boxes((30.0, 0.0)), still, ["car"]) == "clear"  # too far ahead to hold the ego
    assert keyframe_kind(np.zeros((0, 7)), np.zeros((0, 2)), []) == "clear"


def _episode(family, seed, collision, timeout, kinds, reach=None):
    return {"family": family, "seed": seed, "collision": collision, "timeout": timeout, "kind": kinds,
            "reach": reach or [5.0] * len(kinds), "speed": [0.0 if k else 3.0 for k in kinds]}  # fmt: skip


def test_summary_counts_standing_keyframes_by_kind() -> None:
    eps = [_episode("merge", 1, 0, 1, ["queued", None, "clear", "clear"], [1.0, 9.0, 1.5, 8.0]),
           _episode("merge", 2, 1, 0, [None, None])]  # fmt: skip
    row = summarise(eps)
    assert (row["episodes"], row["keyframes"], row["standing"], row["collisions"], row["timeouts"]) == (2, 6, 3, 1, 1)
    assert [row[k] for k in KINDS] == [1, 0, 2] and row["plan_stands"] == 2
    assert row["standing_share"] == 0.5
    assert row["mean_speed"] == 1.5 and row["crawl_share"] == 0.5  # speeds 0, 3, 0, 0 and 3, 3
    assert row["crawling_episodes"] == 1  # 3 of 4 keyframes below 2 m/s: at least half the episode crawls
    crawl = dict(_episode("city", 3, 0, 1, [None] * 5), speed=[1.0, 1.5, 0.9, 1.9, 3.0])
    assert summarise([crawl])["crawling_episodes"] == 1 and summarise([crawl])["standing"] == 0
    assert summarise([])["keyframes"] == 0


def test_only_one_times_out_skips_collisions_and_ties() -> None:
    a = [_episode("merge", s, c, t, []) for s, c, t in [(1, 0, 1), (2, 0, 0), (3, 1, 1), (4, 0, 1), (5, 0, 0)]]
    b = [_episode("merge", s, c, t, []) for s, c, t in [(1, 0, 0), (2, 0, 1), (3, 0, 0), (4, 0, 1), (6, 0, 1)]]
    assert only_one_times_out(a, b) == {"a": ["merge:1"], "b": ["merge:2"]}
