"""The one home of the geometry everyone shares.

Metrics, the expert, collision-aware rescoring and MRSA all use these functions instead of writing their own box test
or TTC. Everything is vectorised and broadcasts over leading axes. Functions marked "array" accept numpy arrays or
torch tensors and return the same kind; the others are torch only.

Frames: SE(2) poses are (..., 3) = x, y, yaw of a frame's origin and heading expressed in a parent frame.
"""

from __future__ import annotations

import math
from typing import Any, TypeVar

import numpy as np
import torch

Array = TypeVar("Array", np.ndarray, torch.Tensor)
Angle = TypeVar("Angle", float, np.ndarray, torch.Tensor)

TTC_EPS = 1e-3
"""Added to the closing speed in the TTC denominator (paper: epsilon = 1e-3)."""
TTC_MAX = 8.0
"""TTC cap in seconds (paper: 8.0)."""
RISK_TAU = 2.0
"""TTC decay of the risk kernel in seconds (paper leaves it open; our default)."""
RISK_SIGMA = 5.0
"""Distance decay of the risk kernel in metres (paper leaves it open; our default)."""
STATIC_MOTION = 0.5
"""Metres below which a trajectory counts as static and keeps heading straight ahead (see trajectory_headings and
first_to_last_distance for the two ways of measuring it)."""


def _xp(x: Array):
    return torch if isinstance(x, torch.Tensor) else np


def wrap_angle(angle: Angle) -> Angle:
    """(array or float) Angles wrapped into [-pi, pi)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


def rotate(points: Array, yaw: Array | float) -> Array:
    """(array) Rotate points (..., 2) counter-clockwise by yaw, which broadcasts against points[..., 0]."""
    xp = _xp(points)
    if isinstance(yaw, np.ndarray | torch.Tensor):
        c, s = xp.cos(yaw), xp.sin(yaw)
    else:
        c, s = math.cos(yaw), math.sin(yaw)
    x, y = points[..., 0], points[..., 1]
    return xp.stack([c * x - s * y, s * x + c * y], -1)


def to_frame(points: Array, pose: Array) -> Array:
    """(array) Points (..., 2) given in a parent frame -> the frame whose pose (..., 3) is given in that parent.

    pose[..., :2] broadcasts against points and pose[..., 2] against points[..., 0]: add axes for extra point axes,
    e.g. to_frame(traj (B, T, 2), pose[:, None] (B, 1, 3)).
    """
    return rotate(points - pose[..., :2], -pose[..., 2])


def from_frame(points: Array, pose: Array) -> Array:
    """(array) Points (..., 2) in the frame with pose (..., 3) -> the parent frame. Inverse of to_frame."""
    return rotate(points, pose[..., 2]) + pose[..., :2]


def relative_pose(pose: Array, reference: Array) -> Array:
    """(array) `pose` (..., 3) expressed in the frame of `reference` (..., 3); both given in the same parent."""
    xp = _xp(pose)
    xy = to_frame(pose[..., :2], reference)
    return xp.concatenate([xy, wrap_angle(pose[..., 2:3] - reference[..., 2:3])], -1)


def box_corners(boxes: Array) -> Array:
    """(array) BEV boxes (..., 5) = x, y, length, width, yaw -> corners (..., 4, 2), counter-clockwise."""
    signs: Any = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]], dtype=np.float64)
    if isinstance(boxes, torch.Tensor):
        signs = torch.as_tensor(signs, dtype=boxes.dtype, device=boxes.device)
    half = boxes[..., None, 2:4] * signs  # (..., 4, 2)
    return rotate(half, boxes[..., None, 4]) + boxes[..., None, 0:2]


def boxes_intersect(a: torch.Tensor, b: torch.Tensor, tol: float = 1e-9) -> torch.Tensor:
    """Whether BEV boxes a (..., 5) and b (..., 5) intersect (broadcast), by the separating-axis theorem.

    Touching boundaries count as intersecting (shapely's `intersects`): the boxes are apart only when some axis shows a
    gap larger than `tol` metres.
    """
    ca, cb = box_corners(a), box_corners(b)  # (..., 4, 2)
    ca, cb = torch.broadcast_tensors(ca, cb)
    ya, yb = torch.broadcast_tensors(a[..., 4], b[..., 4])
    # Axes: each box's heading and its normal -> (..., 4, 2)
    axes = torch.stack(
        [
            torch.cos(ya),
            torch.sin(ya),
            -torch.sin(ya),
            torch.cos(ya),
            torch.cos(yb),
            torch.sin(yb),
            -torch.sin(yb),
            torch.cos(yb),
        ],
        -1,
    ).reshape(*ya.shape, 4, 2)
    pa = torch.einsum("...kd,...ad->...ak", ca, axes)  # (..., 4 axes, 4 corners)
    pb = torch.einsum("...kd,...ad->...ak", cb, axes)
    gap = torch.maximum(pb.amin(-1) - pa.amax(-1), pa.amin(-1) - pb.amax(-1))  # (..., 4)
    return (gap <= tol).all(-1)


def difference_headings(traj: torch.Tensor) -> torch.Tensor:
    """Heading per step (..., T) of trajectories (..., T, 2) that start at the origin (not included), no static rule.

    With the origin prepended (q_0 = 0), step t's heading is the direction of q_{t+1} - q_{t-1} (central difference);
    the last step uses q_T - q_{T-1}. A zero-length difference gives yaw 0 (straight ahead). Radians.
    """
    zero = torch.zeros_like(traj[..., :1, :])
    q = torch.cat([zero, traj], -2)  # (..., T+1, 2)
    diff = torch.cat([q[..., 2:, :] - q[..., :-2, :], q[..., -1:, :] - q[..., -2:-1, :]], -2)  # (..., T, 2)
    return torch.atan2(diff[..., 1], diff[..., 0])


def trajectory_headings(traj: torch.Tensor, static_motion: float = STATIC_MOTION) -> torch.Tensor:
    """difference_headings (..., T), with yaw 0 at every step when the path is shorter than `static_motion` metres.

    The path is measured from the origin (path_length): the planner's collision-aware rescoring and the agent boxes
    along predicted motion use this. The open-loop collision metric uses SparseDrive's rule instead
    (first_to_last_distance; gamead.metrics.planning.ego_boxes).
    """
    yaw = difference_headings(traj)
    static = path_length(traj)[..., None] < static_motion  # (..., 1)
    return torch.where(static, torch.zeros_like(yaw), yaw)


def path_length(traj: torch.Tensor) -> torch.Tensor:
    """Length (...,) of the path through trajectories (..., T, 2) that start at the origin (not included)."""
    q = torch.cat([torch.zeros_like(traj[..., :1, :]), traj], -2)  # (..., T+1, 2)
    return (q[..., 1:, :] - q[..., :-1, :]).norm(dim=-1).sum(-1)


def first_to_last_distance(traj: torch.Tensor) -> torch.Tensor:
    """Straight-line distance (...,) from the first to the last waypoint of (..., T, 2); the origin is not counted.

    SparseDrive's planning_eval.py get_yaw calls a plan static when this is under 0.5 m. It differs from path_length
    for a plan that moves in its first step and then stops (about 0 here, the first step's length there).
    """
    return (traj[..., -1, :] - traj[..., 0, :]).norm(dim=-1)


def velocity_from_positions(traj: Array, origin: Array | None = None, dt: float = 0.5) -> Array:
    """(array) Finite-difference velocity (..., T, 2) of positions (..., T, 2) with `origin` (..., 2) prepended.

    origin defaults to zeros (the ego at the frame origin); pass an agent's current position for agent futures.
    """
    xp = _xp(traj)
    first = xp.zeros_like(traj[..., :1, :]) if origin is None else origin[..., None, :]
    q = xp.concatenate([first + 0 * traj[..., :1, :], traj], -2)  # (..., T+1, 2)
    return (q[..., 1:, :] - q[..., :-1, :]) / dt


def time_to_collision(
    p_rel: torch.Tensor, v_rel: torch.Tensor, eps: float = TTC_EPS, ttc_max: float = TTC_MAX
) -> torch.Tensor:
    """TTC = min(d / (max(0, -(p_rel . v_rel) / |p_rel|) + eps), ttc_max) for (..., 2) relative states -> (...).

    p_rel = p_agent - p_ego, v_rel = v_agent - v_ego. At d = 0 the TTC is 0 (already at the same spot).
    """
    dist = p_rel.norm(dim=-1)
    closing = torch.clamp(-(p_rel * v_rel).sum(-1) / dist.clamp_min(1e-12), min=0.0)
    return torch.clamp(dist / (closing + eps), max=ttc_max)


def risk_kernel(
    ttc: torch.Tensor, dist: torch.Tensor, tau: float = RISK_TAU, sigma: float = RISK_SIGMA
) -> torch.Tensor:
    """The joint exponential exp(-TTC / tau) * exp(-d / sigma), in (0, 1]."""
    return torch.exp(-ttc / tau - dist / sigma)


def pairwise_risk(
    ego_pos: torch.Tensor,
    ego_vel: torch.Tensor,
    agent_pos: torch.Tensor,
    agent_vel: torch.Tensor,
    tau: float = RISK_TAU,
    sigma: float = RISK_SIGMA,
    eps: float = TTC_EPS,
    ttc_max: float = TTC_MAX,
) -> torch.Tensor:
    """Risk r = exp(-TTC/tau) exp(-d/sigma) between ego and agent states (..., 2), broadcast -> (...).

    The PRE metric and MRSA's risk matrix both reduce this same kernel (max over agents / modes / steps).
    """
    p_rel = agent_pos - ego_pos
    v_rel = agent_vel - ego_vel
    ttc = time_to_collision(p_rel, v_rel, eps, ttc_max)
    return risk_kernel(ttc, p_rel.norm(dim=-1), tau, sigma)


def hausdorff(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Symmetric Hausdorff distance between point sets a (..., T, 2) and b (..., U, 2), broadcast -> (...)."""
    d = (a[..., :, None, :] - b[..., None, :, :]).norm(dim=-1)  # (..., T, U)
    return torch.maximum(d.amin(-1).amax(-1), d.amin(-2).amax(-1))


def resample_polyline(points: np.ndarray, num: int) -> np.ndarray:
    """Resample a polyline (L, 2) to `num` points evenly spaced by arc length (endpoints kept). Returns (num, 2)."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[0] == 0:
        raise ValueError(f"resample_polyline: expected a (L, 2) polyline with L >= 1, got shape {points.shape}")
    if points.shape[0] == 1:
        return np.repeat(points, num, axis=0)
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return np.repeat(points[:1], num, axis=0)
    target = np.linspace(0.0, s[-1], num)
    return np.stack([np.interp(target, s, points[:, 0]), np.interp(target, s, points[:, 1])], -1)


def box_gap(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Distance in metres between BEV boxes a (..., 5) and b (..., 5) (broadcast); 0 where they intersect.

    For two disjoint convex polygons the distance is reached between a corner of one and an edge of the other, so it
    is the smallest corner-to-edge distance, both ways. (Added for the world expert's clearance cost.)
    """
    ca, cb = torch.broadcast_tensors(box_corners(a), box_corners(b))  # (..., 4, 2)
    d = torch.minimum(_corner_edge_distance(ca, cb), _corner_edge_distance(cb, ca))
    return torch.where(boxes_intersect(a, b), torch.zeros_like(d), d)


def _corner_edge_distance(points: torch.Tensor, polygon: torch.Tensor) -> torch.Tensor:
    """Smallest distance from the corners (..., 4, 2) to the edges of polygon (..., 4, 2) -> (...)."""
    start = polygon
    seg = torch.roll(polygon, -1, dims=-2) - start  # (..., 4 edges, 2)
    rel = points[..., :, None, :] - start[..., None, :, :]  # (..., 4 corners, 4 edges, 2)
    t = (rel * seg[..., None, :, :]).sum(-1) / (seg**2).sum(-1)[..., None, :].clamp_min(1e-12)
    closest = start[..., None, :, :] + t.clamp(0.0, 1.0)[..., None] * seg[..., None, :, :]
    return (points[..., :, None, :] - closest).norm(dim=-1).amin(dim=(-1, -2))


def inverse_4x4(m: torch.Tensor) -> torch.Tensor:
    """The inverse of homogeneous matrices (..., 4, 4) by the adjugate over 2 x 2 minors (Laplace expansion).

    The same values as torch.linalg.inv for well-conditioned matrices (lidar2img, poses: to ~1e-15 relative in
    float64), written in plain products so that it exports to ONNX, which has no matrix inverse.
    """
    a = [[m[..., i, j] for j in range(4)] for i in range(4)]
    s = [a[0][0] * a[1][1] - a[1][0] * a[0][1], a[0][0] * a[1][2] - a[1][0] * a[0][2],
         a[0][0] * a[1][3] - a[1][0] * a[0][3], a[0][1] * a[1][2] - a[1][1] * a[0][2],
         a[0][1] * a[1][3] - a[1][1] * a[0][3], a[0][2] * a[1][3] - a[1][2] * a[0][3]]  # fmt: skip
    c = [a[2][0] * a[3][1] - a[3][0] * a[2][1], a[2][0] * a[3][2] - a[3][0] * a[2][2],
         a[2][0] * a[3][3] - a[3][0] * a[2][3], a[2][1] * a[3][2] - a[3][1] * a[2][2],
         a[2][1] * a[3][3] - a[3][1] * a[2][3], a[2][2] * a[3][3] - a[3][2] * a[2][3]]  # fmt: skip
    det = s[0] * c[5] - s[1] * c[4] + s[2] * c[3] + s[3] * c[2] - s[4] * c[1] + s[5] * c[0]
    rows = [
        [a[1][1] * c[5] - a[1][2] * c[4] + a[1][3] * c[3], -a[0][1] * c[5] + a[0][2] * c[4] - a[0][3] * c[3],
         a[3][1] * s[5] - a[3][2] * s[4] + a[3][3] * s[3], -a[2][1] * s[5] + a[2][2] * s[4] - a[2][3] * s[3]],
        [-a[1][0] * c[5] + a[1][2] * c[2] - a[1][3] * c[1], a[0][0] * c[5] - a[0][2] * c[2] + a[0][3] * c[1],
         -a[3][0] * s[5] + a[3][2] * s[2] - a[3][3] * s[1], a[2][0] * s[5] - a[2][2] * s[2] + a[2][3] * s[1]],
        [a[1][0] * c[4] - a[1][1] * c[2] + a[1][3] * c[0], -a[0][0] * c[4] + a[0][1] * c[2] - a[0][3] * c[0],
         a[3][0] * s[4] - a[3][1] * s[2] + a[3][3] * s[0], -a[2][0] * s[4] + a[2][1] * s[2] - a[2][3] * s[0]],
        [-a[1][0] * c[3] + a[1][1] * c[1] - a[1][2] * c[0], a[0][0] * c[3] - a[0][1] * c[1] + a[0][2] * c[0],
         -a[3][0] * s[3] + a[3][1] * s[1] - a[3][2] * s[0], a[2][0] * s[3] - a[2][1] * s[1] + a[2][2] * s[0]],
    ]  # fmt: skip
    adjugate = torch.stack([torch.stack(row, -1) for row in rows], -2)  # (..., 4, 4)
    return adjugate / det[..., None, None]


def top_k_indices(x: torch.Tensor, k: int, dim: int = -1) -> torch.Tensor:
    """Indices of the k largest entries along `dim`, largest first, ties broken toward the lower index.

    torch.topk leaves the order of equal values unspecified, while ONNX's TopK takes the lower index first; a
    rendered image's uniform sky and road make equal scores common, so the model picks with this rule in PyTorch
    (a stable descending sort) and in an exported graph (TopK itself), and the two choose the same entries.
    """
    if torch.onnx.is_in_onnx_export():
        return x.topk(k, dim=dim).indices
    return torch.sort(x, dim=dim, descending=True, stable=True).indices.narrow(dim, 0, k)


def append_zeros(x: torch.Tensor, count: int, dim: int = 1) -> torch.Tensor:
    """x with `count` zero (False) entries appended along `dim`.

    An exported graph takes any number of agents and map elements, but a traced graph keeps the branch its example
    took, and a top-k of min(k, n) entries branches on n. Where torch.onnx is exporting, the model's top-k selections
    therefore first append k masked entries (this), select, and drop them again: the same result for every n, since
    each of them ranks masked entries last and ignores them (docs/export.md)."""
    shape = list(x.shape)
    shape[dim] = count
    return torch.cat([x, x.new_zeros(shape)], dim)
