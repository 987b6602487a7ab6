"""The kerbs of a road network: where the crowd (crowd.py) may stand, walk, ride and cross, in highway-env's frame.

A kerb is the right edge of a straight lane that borders the road side (a continuous right line): beyond it lie the
parking band and the sidewalk (crowd.py), across the road from it the opposite kerb (`far_edge`, where a crosswalk
leads). Only the stretch of a kerb within CROWD_REACH m of the ego's route is populated (`Kerb.populated`). The
queries here read the road network and nothing of the crowd's behaviour.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
from highway_env.road.lane import LineType, StraightLane
from highway_env.road.road import RoadNetwork

CROWD_REACH = 130.0
"""Kerb stretches farther than this from every route point stay empty (metres)."""


@dataclasses.dataclass
class Kerb:
    """The right edge of a straight lane that borders the road side (highway-env frame).

    Attributes:
        lane_index: the lane.
        start: (2,) the edge point at the lane's start.
        direction: (2,) unit vector along the lane.
        outward: (2,) unit vector off the road (the lane's + lateral).
        length: metres.
        half_width: half the lane width.
        populated: (lo, hi) arc lengths within CROWD_REACH of the route (lo > hi when none).
    """

    lane_index: tuple
    start: np.ndarray
    direction: np.ndarray
    outward: np.ndarray
    length: float
    half_width: float
    populated: tuple[float, float]

    def point(self, s: float, off: float) -> np.ndarray:
        """The point at arc length s and `off` metres beyond the lane edge (negative: into the lane)."""
        return self.start + s * self.direction + off * self.outward

    @property
    def heading(self) -> float:
        return math.atan2(self.direction[1], self.direction[0])


def kerbs_of(network: RoadNetwork, route_points: np.ndarray) -> list[Kerb]:
    """Every kerb of the network (straight lanes >= 15 m with a continuous right line), with its populated range."""
    out = []
    probe = route_points[:: max(1, len(route_points) // 200)]
    for a, to_dict in network.graph.items():
        for b, lanes in to_dict.items():
            for i, lane in enumerate(lanes):
                if type(lane) is not StraightLane or lane.length < 15.0:
                    continue
                if lane.line_types[1] not in (LineType.CONTINUOUS, LineType.CONTINUOUS_LINE):
                    continue
                half = lane.width / 2.0
                start = lane.start + half * lane.direction_lateral
                s = np.arange(0.0, min(lane.length, 2000.0), 5.0)
                pts = start + s[:, None] * lane.direction
                d = np.linalg.norm(pts[:, None] - probe[None], axis=-1).min(1)
                near = s[d <= CROWD_REACH]
                span = (float(near.min()), float(min(near.max() + 5.0, lane.length))) if len(near) else (1.0, 0.0)
                out.append(Kerb((a, b, i), start, lane.direction.copy(), lane.direction_lateral.copy(),
                                float(min(lane.length, 2000.0)), half, span))  # fmt: skip
    return out


def ends_at_junction(network: RoadNetwork, kerb: Kerb) -> bool:
    """The kerb's lane ends where roads branch or bend (not where one straight lane simply goes on)."""
    following = network.graph.get(kerb.lane_index[1], {})
    lanes = [lane for group in following.values() for lane in group]
    return len(following) > 1 or any(type(lane) is not StraightLane for lane in lanes)


def lanes_beside(network: RoadNetwork, kerb: Kerb) -> int:
    """How many lanes the kerb's road has (its own included)."""
    a, b, _ = kerb.lane_index
    return len(network.graph[a][b])


def far_edge(kerbs: Sequence[Kerb], kerb: Kerb, near: np.ndarray) -> np.ndarray | None:
    """The road's other edge straight across from `near` (the nearest other kerb 3-25 m away), if any."""
    best, best_t = None, math.inf
    for other in kerbs:
        if other is kerb or float(np.dot(other.outward, kerb.outward)) > -0.9:
            continue
        rel = near - other.start
        s = float(np.dot(rel, other.direction))
        t = float(np.dot(rel, other.outward))  # negative: near lies on the road side of `other`
        if 0.0 <= s <= other.length and 3.0 <= -t <= 25.0 and -t < best_t:
            best, best_t = other.point(s, 0.0), -t
    return best
