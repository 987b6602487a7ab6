"""Lane routes: dense centreline polylines through a sequence of highway-env lanes (highway-env's frame)."""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Sequence

import numpy as np


@dataclasses.dataclass
class Route:
    """A dense polyline through a sequence of lanes, in highway-env's frame.

    Attributes:
        points: (S, 2) centreline points about `spacing` metres apart.
        s: (S,) arc length at each point, from 0.
        lanes: the lane indices it runs through, in order.
    """

    points: np.ndarray
    s: np.ndarray
    lanes: list[tuple]

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def project(self, position: np.ndarray, hint: int | None = None) -> tuple[float, float, int]:
        """(arc length, signed lateral offset (highway-env sign: + is right of travel), index) of a position."""
        lo, hi = (0, len(self.points)) if hint is None else (max(0, hint - 40), min(len(self.points), hint + 400))
        d = np.linalg.norm(self.points[lo:hi] - position, axis=1)
        i = lo + int(np.argmin(d))
        j = min(i + 1, len(self.points) - 1)
        i0 = j - 1 if j > 0 else 0
        seg = self.points[j] - self.points[i0]
        norm = np.linalg.norm(seg)
        if norm < 1e-9:
            return float(self.s[i]), 0.0, i
        t = float(np.clip(np.dot(position - self.points[i0], seg) / norm**2, 0.0, 1.0))
        rel = position - self.points[i0]
        lateral = float((seg[0] * rel[1] - seg[1] * rel[0]) / norm)
        return float(self.s[i0] + t * norm), lateral, i

    def interpolate(self, s: float | np.ndarray) -> np.ndarray:
        """Points (..., 2) at arc lengths s (...), clamped to the route."""
        s = np.clip(s, 0.0, self.length)
        return np.stack([np.interp(s, self.s, self.points[:, 0]), np.interp(s, self.s, self.points[:, 1])], -1)

    def tangent(self, s: float | np.ndarray) -> np.ndarray:
        """Unit tangents (..., 2) at arc lengths s."""
        ahead, behind = self.interpolate(s + 0.5), self.interpolate(s - 0.5)
        d = ahead - behind
        return d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)

    def curvature(self) -> np.ndarray:
        """(S,) absolute curvature in 1/m: heading change over a 9-point (about 8 m) window per metre.

        The wide window irons out the small heading kinks where highway-env's lane pieces meet.
        """
        heading = np.unwrap(np.arctan2(*np.gradient(self.points, axis=0)[:, ::-1].T))
        half = 4
        idx = np.arange(len(heading))
        lo, hi = np.clip(idx - half, 0, len(heading) - 1), np.clip(idx + half, 0, len(heading) - 1)
        return np.abs(heading[hi] - heading[lo]) / np.maximum(self.s[hi] - self.s[lo], 1e-6)


def build_route(network, lanes: Sequence[tuple], spacing: float = 1.0, max_lane_length: float = 2000.0) -> Route:
    """Sample the centrelines of consecutive lanes into one Route (points every `spacing` m, long lanes capped)."""
    pieces = []
    for index in lanes:
        lane = network.get_lane(index)
        length = min(float(lane.length), max_lane_length)
        s = np.arange(0.0, length + 1e-9, spacing)
        pieces.append(np.array([lane.position(v, 0.0) for v in s]))
    points = np.concatenate(pieces)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-3])
    points = points[keep]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    return Route(points=points, s=s, lanes=list(lanes))


def resolve_lanes(network, nodes: Sequence[str], first_id: int) -> list[tuple]:
    """Lane indices along a node path, starting on lane `first_id`; each next lane is the one closest in position."""
    lanes = [(nodes[0], nodes[1], first_id)]
    for a, b in itertools.pairwise(nodes[1:]):
        end = network.get_lane(lanes[-1]).position(network.get_lane(lanes[-1]).length, 0.0)
        candidates = network.graph[a][b]
        i = int(np.argmin([np.linalg.norm(lane.position(0.0, 0.0) - end) for lane in candidates]))
        lanes.append((a, b, i))
    return lanes
