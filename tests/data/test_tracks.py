"""The converters' shared track helpers: known values, the masks at the scene's ends, empty agent lists."""

from __future__ import annotations

import math

import numpy as np

from gamead.data.tracks import agent_arrays, ego_track, future_track
from gamead.types import MOTION_STEPS, BoxIndex


def test_ego_track_in_the_keyframe_frame_with_masked_ends() -> None:
    poses = np.array([[0.0, 0.0, math.pi / 2], [0.0, 1.0, math.pi / 2], [0.0, 3.0, math.pi / 2]])  # driving north
    xy, mask = ego_track(poses, 1, [-2, -1, 1, 2])
    assert mask.tolist() == [False, True, True, False]
    np.testing.assert_allclose(xy, [[-1.0, 0.0], [-1.0, 0.0], [2.0, 0.0], [2.0, 0.0]], atol=1e-12)  # x forward


def test_future_track_holes_are_masked() -> None:
    pose = np.array([10.0, 0.0, 0.0])
    traj, mask = future_track(lambda j: None if j % 2 else np.array([10.0 + j, 1.0]), pose)
    assert traj.shape == (MOTION_STEPS, 2) and mask.tolist() == [j % 2 == 0 for j in range(MOTION_STEPS)]
    np.testing.assert_allclose(traj[mask], [[j, 1.0] for j in range(0, MOTION_STEPS, 2)])
    assert (traj[~mask] == 0).all()


def test_agent_arrays_empty_and_one() -> None:
    empty = agent_arrays([], [], [], [], [], [], [])
    assert empty["agent_boxes"].shape == (0, len(BoxIndex)) and empty["agent_future"].shape == (0, MOTION_STEPS, 2)
    assert empty["agent_class"].dtype == np.int64 and empty["agent_future_mask"].dtype == bool
    one = agent_arrays([np.arange(len(BoxIndex), dtype=float)], [np.ones(2)], [3], [7], [12],
                       [np.zeros((MOTION_STEPS, 2))], [np.ones(MOTION_STEPS, dtype=bool)])  # fmt: skip
    assert one["agent_track_id"].tolist() == [7] and one["agent_boxes"].shape == (1, len(BoxIndex))
