"""Static road geometry of a highway-env network and the map elements cut from it (SparseDrive's online-map setup).

Every painted lane line of highway-env becomes a polyline; striped lines are "divider", continuous lines (road edges)
are "boundary"; crosswalks of the crowd (crowd.py) are "ped_crossing", their closed outline as one polyline. They
are sampled every 0.5 m, cropped to the perception patch x in [-30, 30], y in [-15, 15] of the
ego frame (SparseDrive's 60 x 30 m), cut into pieces of at most `map_piece_length` metres, pieces under 1 m dropped,
and each resampled by arc length to MAP_POINTS points. The lane surfaces (polygons) are the renderer's road.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
from highway_env.road.lane import AbstractLane, LineType

from gamead import geometry
from gamead.types import MAP_CLASSES, MAP_POINTS
from gamead.world.families import WorldConfig
from gamead.world.highway import he_to_global

DIVIDER, BOUNDARY = MAP_CLASSES.index("divider"), MAP_CLASSES.index("boundary")
PED_CROSSING = MAP_CLASSES.index("ped_crossing")


@dataclasses.dataclass
class RoadGeometry:
    """The static lane geometry of a road, in the canonical GLOBAL frame.

    Attributes:
        lines: painted lane lines, each (L, 2) sampled every 0.5 m.
        line_class: MAP_CLASSES index per line (striped -> divider, continuous -> boundary).
        line_dashed: whether each line is painted dashed (highway-env STRIPED).
        lane_polygons: per lane, a closed (L, 2) polygon of the drivable surface (left edge + reversed right edge).
        lane_centres: per lane, its (L, 2) centreline every 2 m (used to cull far lanes).
        crossings: crosswalk outlines (4, 2) (crowd.py), map class ped_crossing (the closed outline as a polyline).
        sidewalks: sidewalk polygons (4, 2), for the renderer only.
        parking: parking-band polygons (4, 2) beside the lanes, road surface for the renderer.
    """

    lines: list[np.ndarray]
    line_class: list[int]
    line_dashed: list[bool]
    lane_polygons: list[np.ndarray]
    lane_centres: list[np.ndarray]
    crossings: list[np.ndarray] = dataclasses.field(default_factory=list)
    sidewalks: list[np.ndarray] = dataclasses.field(default_factory=list)
    parking: list[np.ndarray] = dataclasses.field(default_factory=list)


def _sample_lane(lane: AbstractLane, lateral_sign: float, step: float, max_length: float) -> np.ndarray:
    length = min(float(lane.length), max_length)
    s = np.append(np.arange(0.0, length, step), length)
    return he_to_global(np.array([lane.position(v, lateral_sign * lane.width_at(v) / 2.0) for v in s]))


def road_geometry(network, max_length: float = 2000.0) -> RoadGeometry:
    """Extract lane lines and surfaces from a highway-env RoadNetwork (lanes longer than max_length are cut)."""
    lines, classes, dashed, polygons, centres = [], [], [], [], []
    for lane in network.lanes_list():
        for side, sign in ((0, -1.0), (1, 1.0)):
            kind = lane.line_types[side]
            if kind == LineType.NONE:
                continue
            lines.append(_sample_lane(lane, sign, 0.5, max_length))
            classes.append(DIVIDER if kind == LineType.STRIPED else BOUNDARY)
            dashed.append(kind == LineType.STRIPED)
        left, right = _sample_lane(lane, -1.0, 2.0, max_length), _sample_lane(lane, 1.0, 2.0, max_length)
        polygons.append(np.concatenate([left, right[::-1]]))
        centres.append((left + right) / 2.0)
    return RoadGeometry(lines, classes, dashed, polygons, centres)


def _inside_runs(points: np.ndarray, inside: np.ndarray) -> list[np.ndarray]:
    """Maximal runs of consecutive points with inside True."""
    if not inside.any():
        return []
    edges = np.flatnonzero(np.diff(np.concatenate([[0], inside.astype(np.int8), [0]])))
    return [points[a:b] for a, b in zip(edges[::2], edges[1::2], strict=True)]


def _split_run(run: np.ndarray, max_length: float) -> list[np.ndarray]:
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(run, axis=0), axis=1))])
    pieces = max(1, math.ceil(s[-1] / max_length - 1e-9))
    cuts = np.searchsorted(s, np.linspace(0.0, s[-1], pieces + 1)[1:-1])
    bounds = [0, *cuts.tolist(), len(run) - 1]
    return [run[a : b + 1] for a, b in itertools.pairwise(bounds)]


def _densify(points: np.ndarray, step: float) -> np.ndarray:
    """A polyline (L, 2) with points inserted so that no segment is longer than `step` metres."""
    out = [points[:1]]
    for a, b in itertools.pairwise(points):
        n = max(1, math.ceil(float(np.linalg.norm(b - a)) / step))
        out.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.concatenate(out)


def map_elements(geom: RoadGeometry, pose: np.ndarray, cfg: WorldConfig) -> tuple[np.ndarray, np.ndarray]:
    """Map polylines (K, MAP_POINTS, 2) and classes (K,) in the ego frame of `pose` (global x, y, yaw)."""
    polylines, classes = [], []
    outlines = [_densify(np.concatenate([c, c[:1]]), 0.5) for c in geom.crossings]
    lines = list(zip(geom.lines, geom.line_class, strict=True)) + [(o, PED_CROSSING) for o in outlines]
    for line, cls in lines:
        local = geometry.to_frame(line, pose)
        inside = (
            (local[:, 0] >= cfg.map_x[0])
            & (local[:, 0] <= cfg.map_x[1])
            & (local[:, 1] >= cfg.map_y[0])
            & (local[:, 1] <= cfg.map_y[1])
        )
        for run in _inside_runs(local, inside):
            for piece in _split_run(run, cfg.map_piece_length) if len(run) > 1 else []:
                if np.linalg.norm(np.diff(piece, axis=0), axis=1).sum() < 1.0:
                    continue
                polylines.append(geometry.resample_polyline(piece, MAP_POINTS))
                classes.append(cls)
    if not polylines:
        return np.zeros((0, MAP_POINTS, 2)), np.zeros(0, dtype=np.int64)
    return np.stack(polylines), np.asarray(classes, dtype=np.int64)
