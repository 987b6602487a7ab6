"""The best-F1 confidence threshold: a hand-made case with known values, ties, no hit, and a hypothesis property
against brute force (every candidate threshold, the agents above it matched afresh)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gamead.metrics.center_ap import match_frame
from gamead.metrics.operating_point import best_f1_threshold


def test_known_values() -> None:
    # frame 1: a hit at 0.9 and a miss at 0.4; frame 2: a hit at 0.2; two GT
    frames = [(np.array([0.9, 0.4]), np.array([[10.0, 0.0], [0.0, 20.0]]), np.array([[10.5, 0.0]])),
              (np.array([0.2]), np.array([[5.0, 5.0]]), np.array([[5.0, 6.0]]))]  # fmt: skip
    # keep 1: F1 2/3; keep 2: 2/4; keep 3: 4/5
    point = best_f1_threshold(frames)
    assert point is not None
    assert point.threshold == 0.2 and point.f1 == pytest.approx(0.8)
    assert point.precision == pytest.approx(2 / 3) and point.recall == 1.0
    assert (point.agents, point.targets) == (3, 2)
    # the hit at 0.2 is 1 m away: with a 0.5 m radius only the first agent is a hit
    tight = best_f1_threshold(frames, radius=0.6)
    assert tight is not None and tight.threshold == 0.9 and tight.f1 == pytest.approx(2 / 3)


def test_ties_stay_together_and_no_hit_is_none() -> None:
    # two agents at 0.5: one hit, one miss; a threshold cannot keep one without the other
    frames = [(np.array([0.5, 0.5, 0.1]), np.array([[0.0, 0.0], [30.0, 0.0], [9.0, 9.0]]),
               np.array([[0.0, 0.0], [9.0, 9.0]]))]  # fmt: skip
    point = best_f1_threshold(frames)
    assert point is not None and point.threshold == 0.1 and point.f1 == pytest.approx(4 / 5)
    assert best_f1_threshold([(np.array([0.9]), np.array([[50.0, 0.0]]), np.array([[0.0, 0.0]]))]) is None
    assert best_f1_threshold([]) is None
    with pytest.raises(ValueError, match="radius"):
        best_f1_threshold(frames, radius=0.0)
    with pytest.raises(ValueError, match="2 confidences for 1 agent"):
        best_f1_threshold([(np.array([0.1, 0.2]), np.zeros((1, 2)), np.zeros((0, 2)))])


def _brute_force(frames, radius):
    best = None
    for t in sorted({float(c) for conf, _, _ in frames for c in conf}, reverse=True):
        tp = kept = gt = 0
        for conf, xy, g in frames:
            keep = conf >= t
            tp += int(match_frame(xy[keep], conf[keep], g, radius).sum())
            kept += int(keep.sum())
            gt += len(g)
        f1 = 2 * tp / (kept + gt)
        if best is None or f1 > best[1] + 1e-12:
            best = (t, f1)
    return best


@st.composite
def _frames(draw):
    out = []
    for _ in range(draw(st.integers(1, 4))):
        n, m = draw(st.integers(0, 6)), draw(st.integers(0, 4))
        rng = np.random.default_rng(draw(st.integers(0, 10_000)))
        gt = rng.uniform(-10, 10, (m, 2))
        near = gt[rng.integers(0, m, n)] + rng.normal(0, 1.0, (n, 2)) if m else rng.uniform(-10, 10, (n, 2))
        conf = rng.choice([0.1, 0.3, 0.5, 0.7, 0.9], n)  # few values: ties are common
        out.append((conf, near, gt))
    return out


@settings(max_examples=60, deadline=None)
@given(_frames())
def test_matches_brute_force(frames) -> None:
    point = best_f1_threshold(frames)
    expected = _brute_force(frames, 2.0)
    hits = sum(int(match_frame(xy, c, g, 2.0).sum()) for c, xy, g in frames)
    if hits == 0:
        assert point is None
        return
    assert point is not None and expected is not None
    assert point.threshold == expected[0] and point.f1 == pytest.approx(expected[1])
    assert 0.0 < point.precision <= 1.0 and 0.0 < point.recall <= 1.0
