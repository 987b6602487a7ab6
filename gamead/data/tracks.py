"""Pieces every dataset converter shares: the ego's past and future track of a keyframe, an agent's future track, and
the agent fields of a Frame (gamead.types) from per-agent lists."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from gamead.geometry import to_frame
from gamead.types import MOTION_STEPS, PLAN_STEPS, BevBoxIndex, BoxIndex


def ego_track(poses: np.ndarray, k: int, offsets: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """Positions (len(offsets), 2) of the canonical origin at keyframes k + offsets, in frame k, and their mask.

    `poses` (K, 3) are the keyframes' (x, y, yaw) in the global frame. Offsets outside 0..K-1 repeat the nearest valid
    position (the last one for the future, the first for the past) and are masked False.
    """
    idx = np.asarray([k + o for o in offsets])
    mask = (idx >= 0) & (idx < len(poses))
    return to_frame(poses[np.clip(idx, 0, len(poses) - 1), :2], poses[k]), mask


def future_track(later: Callable[[int], np.ndarray | None], pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An agent's future centre (MOTION_STEPS, 2) in the frame of `pose` and its mask: `later(j)` is the agent's global
    (x, y) at keyframe k + j + 1, or None where it is not annotated (then 0, masked False)."""
    traj, mask = np.zeros((MOTION_STEPS, 2)), np.zeros(MOTION_STEPS, dtype=bool)
    for j in range(MOTION_STEPS):
        xy = later(j)
        if xy is not None:
            traj[j] = to_frame(np.asarray(xy, dtype=np.float64)[:2], pose)
            mask[j] = True
    return traj, mask


def agent_arrays(
    boxes: Sequence[np.ndarray], velocity: Sequence[np.ndarray], cls: Sequence[int], track: Sequence[int],
    points: Sequence[int], future: Sequence[np.ndarray], future_mask: Sequence[np.ndarray],
) -> dict[str, np.ndarray]:  # fmt: skip
    """The Frame's agent fields from per-agent lists (boxes in the BoxIndex layout); no agents: (0, ...) arrays."""
    n = len(boxes)
    return {
        "agent_boxes": np.stack(boxes) if n else np.zeros((0, len(BoxIndex))),
        "agent_velocity": np.stack(velocity) if n else np.zeros((0, 2)),
        "agent_class": np.asarray(cls, dtype=np.int64),
        "agent_track_id": np.asarray(track, dtype=np.int64),
        "agent_num_points": np.asarray(points, dtype=np.int64),
        "agent_future": np.stack(future) if n else np.zeros((0, MOTION_STEPS, 2)),
        "agent_future_mask": np.stack(future_mask) if n else np.zeros((0, MOTION_STEPS), dtype=bool),
    }


def future_box_arrays(steps: Sequence[tuple[Sequence[np.ndarray], Sequence[np.ndarray]]]) -> dict[str, np.ndarray]:
    """The Frame's future_boxes fields from PLAN_STEPS (BEV boxes (BevBoxIndex layout), velocities) lists, one per
    future plan step, padded to the most boxes of any step."""
    f = max((len(b) for b, _ in steps), default=0)
    boxes = np.zeros((PLAN_STEPS, f, len(BevBoxIndex)))
    velocity = np.zeros((PLAN_STEPS, f, 2))
    mask = np.zeros((PLAN_STEPS, f), dtype=bool)
    for t, (bev, vel) in enumerate(steps):
        if len(bev):
            boxes[t, : len(bev)] = np.stack(bev)
            velocity[t, : len(bev)] = np.stack(vel)
            mask[t, : len(bev)] = True
    return {"future_boxes": boxes, "future_box_mask": mask, "future_box_velocity": velocity}
