"""The expert's trajectory pieces and interaction terms, as pure functions (expert.py composes them).

Speed and lateral profiles of a candidate (the IDM gap term, the lateral Hermite blend of a lane change), headings
along positions, the conflict zones of a lane route (where stalling blocks crossing or merging traffic, or the
pedestrians of a crosswalk), recording
the rolled-out traffic, and the interaction of an ego trajectory with it: first collision, clearance shortfall and
maximum risk (geometry.boxes_intersect, geometry.box_gap, geometry.pairwise_risk).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np
import torch
from highway_env.road.road import RoadNetwork

from gamead import geometry
from gamead.types import EGO_LENGTH, EGO_WIDTH, PLAN_STEPS, BevBoxIndex
from gamead.world import idm
from gamead.world.expert_config import ExpertConfig
from gamead.world.highway import he_to_global
from gamead.world.routes import Route


def stall_fraction(conflict: np.ndarray, speed: np.ndarray, cfg: ExpertConfig) -> float:
    """Fraction of steps (T+1,) in a conflict zone below stall_speed without accelerating by more than 0.5 m/s^2.

    Crawling or stopping inside an intersection box or a roundabout entry invites deadlocks with yielding traffic
    and hits from traffic that arrives after the horizon; starting off from a stop line is not a stall.
    """
    acc = np.append(np.diff(speed) / cfg.rollout_dt, 0.0)
    return float((conflict & (speed < cfg.stall_speed) & (acc <= 0.5)).mean())


def conflict_zones(net: RoadNetwork, path: Route, margin: float = 1.5) -> np.ndarray:
    """(S,) bool per path point: an ego box there (along the path) comes within `margin` m of a lane that is not on
    the path's roads (so that a stop outside the zone leaves room to the crossing traffic).

    Lanes of the path's own roads (same from/to nodes), their siblings (lanes leaving the same node, i.e. the ego's
    own queue) and oncoming lanes (heading within 30 degrees of opposite, e.g. the other side of the same arm) do not
    count; lanes crossing or merging into the path do.
    """
    from shapely import STRtree
    from shapely.geometry import Polygon

    own = {lane[:2] for lane in path.lanes}
    starts = {lane[0] for lane in path.lanes}
    polygons, owners = [], []
    for a, to_dict in net.graph.items():
        for b, lanes in to_dict.items():
            if (a, b) in own or a in starts:
                continue
            for lane in lanes:
                sample = np.append(np.arange(0.0, min(float(lane.length), 2000.0), 2.0), lane.length)
                half = [lane.width_at(v) / 2.0 for v in sample]
                left = [lane.position(v, -h) for v, h in zip(sample, half, strict=True)]
                right = [lane.position(v, h) for v, h in zip(sample, half, strict=True)]
                polygons.append(Polygon(np.array(left + right[::-1])).buffer(margin))
                owners.append(lane)
    out = np.zeros(len(path.points), dtype=bool)
    if not polygons:
        return out
    tree = STRtree(polygons)
    boxes = _path_boxes(path)
    heading = boxes[:, BevBoxIndex.YAW]
    corners = geometry.box_corners(boxes)  # (S, 4, 2)
    for i, c in enumerate(corners):
        for j in tree.query(Polygon(c), predicate="intersects"):
            lane = owners[int(j)]
            lane_heading = lane.heading_at(lane.local_coordinates(path.points[i])[0])
            if abs(float(geometry.wrap_angle(lane_heading - heading[i]))) < math.radians(150.0):
                out[i] = True
                break
    return out


def crosswalk_zones(path: Route, outlines: Sequence[np.ndarray], margin: float = 0.3) -> np.ndarray:
    """(S,) bool per path point: an ego box there (along the path) comes within `margin` m of a crosswalk.

    `outlines` are the crosswalks' (4, 2) outlines in highway-env's frame (crowd.Crosswalk.outline). A vehicle that
    stops on a crosswalk blocks the pedestrians on it, who may be what the traffic ahead of it waits for.
    """
    from shapely import STRtree
    from shapely.geometry import Polygon

    out = np.zeros(len(path.points), dtype=bool)
    if not len(outlines):
        return out
    tree = STRtree([Polygon(o).buffer(margin) for o in outlines])
    for i, c in enumerate(geometry.box_corners(_path_boxes(path))):
        out[i] = len(tree.query(Polygon(c), predicate="intersects")) > 0
    return out


def _path_boxes(path: Route) -> np.ndarray:
    """(S, 5) ego boxes centred on the path's points, along its tangent."""
    tangent = path.tangent(path.s)
    heading = np.arctan2(tangent[:, 1], tangent[:, 0])
    n = len(heading)
    return np.stack([path.points[:, 0], path.points[:, 1], np.full(n, EGO_LENGTH), np.full(n, EGO_WIDTH), heading], -1)


def lateral_profile(ds: np.ndarray, offset: float, slope: float, speed: float, cfg: ExpertConfig) -> np.ndarray:
    """Lateral offset along arc length ds (from 0): a cubic Hermite from (offset, slope) to (0, 0).

    The blend distance scales with the remaining offset (a full 4 m lane change takes lane_change_time at the current
    speed, at least 15 m), so re-planning every keyframe keeps the lateral speed instead of restarting a slow start.
    """
    blend = max(15.0, speed * cfg.lane_change_time) * float(np.clip(abs(offset) / 4.0, 0.25, 1.0))
    u = np.clip(ds / blend, 0.0, 1.0)
    h00 = 2 * u**3 - 3 * u**2 + 1
    h10 = u**3 - 2 * u**2 + u
    return h00 * offset + h10 * slope * blend * (u < 1.0)


def idm_gap_acc(v: float, v_leader: float, gap: float, cfg: ExpertConfig) -> float:
    """The interaction term of the IDM (gamead.world.idm) with the expert's constants: s0 = 2 m, T = 1.2 s, its own
    a and b, gaps floored at 0.1 m."""
    return idm.interaction(v, v_leader, gap, expert_idm(cfg.max_acc, cfg.comfort_dec))


@functools.lru_cache(maxsize=8)
def expert_idm(max_acc: float, comfort_dec: float) -> idm.IDMParams:
    """The expert's IDM constants for its acceleration limits (cached: the roll-outs call this per step)."""
    return idm.IDMParams(max_acceleration=max_acc, comfort_deceleration=comfort_dec, time_gap=1.2, min_gap=2.0,
                         gap_floor=0.1)  # fmt: skip


def headings(xy: np.ndarray, initial: float) -> np.ndarray:
    """Headings along positions (T+1, 2): direction of travel, held where the ego barely moves."""
    d = np.diff(xy, axis=0)
    out = np.zeros(len(xy))
    last = initial
    out[0] = initial
    for i, step in enumerate(d):
        if np.hypot(*step) > 0.02:
            last = math.atan2(step[1], step[0])
        out[i + 1] = last
    return out


def record_boxes(vehicles: Sequence, boxes: np.ndarray, vels: np.ndarray) -> None:
    for i, v in enumerate(vehicles):
        boxes[i] = (v.position[0], v.position[1], v.LENGTH, v.WIDTH, v.heading)
        vels[i] = v.velocity if hasattr(v, "velocity") else 0.0


def release_yielding(vehicles: Sequence) -> None:
    """Traffic that yields now resumes within 0.5 s (highway-env's YIELD_DURATION = 0): assume it does at once."""
    for v in vehicles:
        if getattr(v, "is_yielding", False):
            v.is_yielding = False
            v.target_speed = v.lane.speed_limit


def interaction(
    states: np.ndarray, boxes: np.ndarray, vels: np.ndarray, cfg: ExpertConfig
) -> tuple[float | None, float, float]:
    """(first colliding step, clearance shortfall, max risk) of an ego trajectory (T+1, 4) against boxes (T+1, N, 5).

    Boxes are also checked half-way between roll-out steps (linear interpolation) so fast crossings cannot tunnel;
    the first colliding step is then a multiple of 0.5. The shortfall is max over steps of
    w(t) ((clearance - gap) / clearance)^2 for gaps under `clearance`, w falling from 1 (now) to 0.5 (horizon).
    """
    ego = np.zeros((len(states), 5))
    ego[:, [BevBoxIndex.X, BevBoxIndex.Y]] = states[:, :2]
    ego[:, BevBoxIndex.LENGTH], ego[:, BevBoxIndex.WIDTH] = EGO_LENGTH, EGO_WIDTH
    ego[:, BevBoxIndex.YAW] = states[:, 2]
    mid_ego = midpoints(ego)
    mid_boxes = midpoints(boxes)
    all_ego = np.concatenate([ego, mid_ego])  # (2T+1, 5): steps then midpoints
    all_boxes = np.concatenate([boxes, mid_boxes])  # (2T+1, N, 5)
    order = np.concatenate([np.arange(len(ego)), np.arange(len(mid_ego)) + 0.5])
    reach = _reach(all_ego, all_boxes, cfg.clearance)  # (N,) boxes that ever come near enough to matter
    e = torch.as_tensor(all_ego)[:, None]  # (T', 1, 5)
    o = torch.as_tensor(all_boxes[:, reach])  # (T', N', 5)
    if o.shape[1]:
        hit_mask = geometry.boxes_intersect(e, o).any(-1).numpy()
        gap = geometry.box_gap(e, o).amin(-1).numpy()  # (T',)
    else:
        hit_mask = np.zeros(len(all_ego), dtype=bool)
        gap = np.full(len(all_ego), np.inf)
    weight = 1.0 - 0.5 * order / (len(ego) - 1)
    shortfall = float((weight * np.clip(1.0 - gap / cfg.clearance, 0.0, None) ** 2).max())
    ego_vel = torch.as_tensor(states[:, 3:4] * np.stack([np.cos(states[:, 2]), np.sin(states[:, 2])], -1))
    risk = geometry.pairwise_risk(
        torch.as_tensor(states[:, None, :2]), ego_vel[:, None], torch.as_tensor(boxes[..., :2]), torch.as_tensor(vels)
    )
    first = lambda m: float(order[m].min()) if m.any() else None  # noqa: E731
    return first(hit_mask), shortfall, float(risk.max())


def _reach(ego: np.ndarray, boxes: np.ndarray, clearance: float) -> np.ndarray:
    """(N,) bool: boxes (T', N, 5) whose centre comes within the two half-diagonals plus `clearance` of the ego's
    (T', 5) at some step. The others can neither touch the ego nor fall short of the clearance, so leaving them out
    of boxes_intersect and box_gap changes nothing (it only saves time in crowded scenes)."""
    half = lambda b: 0.5 * np.hypot(b[..., BevBoxIndex.LENGTH], b[..., BevBoxIndex.WIDTH])  # noqa: E731
    d = np.linalg.norm(boxes[..., :2] - ego[:, None, :2], axis=-1)  # (T', N)
    return (d <= half(ego)[:, None] + half(boxes) + clearance + 1e-6).any(0)


def midpoints(boxes: np.ndarray) -> np.ndarray:
    """Boxes (T+1, ..., 5) half-way between consecutive steps -> (T, ..., 5), yaw interpolated the short way."""
    mid = 0.5 * (boxes[1:] + boxes[:-1])
    dyaw = geometry.wrap_angle(boxes[1:, ..., BevBoxIndex.YAW] - boxes[:-1, ..., BevBoxIndex.YAW])
    mid[..., BevBoxIndex.YAW] = boxes[:-1, ..., BevBoxIndex.YAW] + 0.5 * dyaw
    return mid


def body_extents(body, path: Route, s: float | np.ndarray) -> tuple[float, float]:
    """(lateral, longitudinal) half extents of a body's box relative to a path's direction at arc length s."""
    t = path.tangent(s)
    dh = body.heading - math.atan2(t[1], t[0])
    c, si = abs(math.cos(dh)), abs(math.sin(dh))
    return 0.5 * (c * body.WIDTH + si * body.LENGTH), 0.5 * (c * body.LENGTH + si * body.WIDTH)


def plan_from_states(states: np.ndarray, pose: np.ndarray, per_keyframe: int) -> np.ndarray:
    """Candidate states (T+1, 4) (highway-env frame) -> plan (PLAN_STEPS, 2) in the canonical ego frame of `pose`."""
    idx = np.arange(1, PLAN_STEPS + 1) * per_keyframe
    xy = he_to_global(states[np.minimum(idx, len(states) - 1), :2])
    return geometry.to_frame(xy, pose)
