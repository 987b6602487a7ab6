"""Per-scene 3-D geometry the renderer shares between cameras: box corners, faces, normals, window bands and cast
shadows, and the painted strips of lane markings (dashes included), all in the canonical ego frame (metres)."""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Sequence

import numpy as np

from gamead import geometry
from gamead.types import BoxIndex
from gamead.world.render_scene import RenderScene

LIGHT_DIR = np.array([-0.35, 0.45, 0.82]) / np.linalg.norm([-0.35, 0.45, 0.82])
"""Unit direction towards the light, in the ego frame (high, from the front-left-ish rear)."""

MARKING_WIDTH = 0.15
"""Painted line width in metres."""
DASH_LENGTH = 3.0
"""Metres of paint per dash."""
DASH_PERIOD = 9.0
"""Metres from the start of one dash to the next (3 m dash, 6 m gap)."""
WINDOW_BAND = (0.55, 0.88)
"""Window band on vehicle side faces, as fractions of the box height from its bottom."""
WINDOW_INSET = 0.12
"""Window band inset from each end of a side face, as a fraction of the face width."""
WINDOW_MIN_LENGTH = 2.5
"""Boxes shorter than this (metres) get no window band (pedestrians, cones, bicycles)."""


class BoxFace(enum.IntEnum):
    """The six faces of a cuboid; FACE_VERTICES lists each face's corners as (bottom0, bottom1, top1, top0)."""

    FRONT = 0
    BACK = 1
    LEFT = 2
    RIGHT = 3
    TOP = 4
    BOTTOM = 5


SIDE_FACES = (BoxFace.FRONT, BoxFace.BACK, BoxFace.LEFT, BoxFace.RIGHT)

# Corner index: 0-3 bottom, 4-7 top (corner k + 4 above corner k); bottom corners in geometry.box_corners order
# (front-left, rear-left, rear-right, front-right).
FACE_VERTICES = np.array(
    [
        [0, 3, 7, 4],  # FRONT
        [1, 2, 6, 5],  # BACK
        [0, 1, 5, 4],  # LEFT
        [3, 2, 6, 7],  # RIGHT
        [4, 5, 6, 7],  # TOP
        [0, 1, 2, 3],  # BOTTOM
    ]
)


def box_geometry(boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 7) boxes -> corners (N, 8, 3), outward face normals (N, 6, 3), face centres (N, 6, 3)."""
    n = boxes.shape[0]
    bev = boxes[:, [BoxIndex.X, BoxIndex.Y, BoxIndex.LENGTH, BoxIndex.WIDTH, BoxIndex.YAW]]
    foot = geometry.box_corners(bev)  # (N, 4, 2)
    z0 = boxes[:, BoxIndex.Z] - boxes[:, BoxIndex.HEIGHT] / 2
    z1 = boxes[:, BoxIndex.Z] + boxes[:, BoxIndex.HEIGHT] / 2
    bottom = np.concatenate([foot, np.broadcast_to(z0[:, None, None], (n, 4, 1))], -1)
    top = np.concatenate([foot, np.broadcast_to(z1[:, None, None], (n, 4, 1))], -1)
    corners = np.concatenate([bottom, top], 1)  # (N, 8, 3)
    c, s = np.cos(boxes[:, BoxIndex.YAW]), np.sin(boxes[:, BoxIndex.YAW])
    zero, one = np.zeros(n), np.ones(n)
    normals = np.stack(
        [
            np.stack([c, s, zero], -1),  # FRONT
            np.stack([-c, -s, zero], -1),  # BACK
            np.stack([-s, c, zero], -1),  # LEFT
            np.stack([s, -c, zero], -1),  # RIGHT
            np.stack([zero, zero, one], -1),  # TOP
            np.stack([zero, zero, -one], -1),  # BOTTOM
        ],
        1,
    )  # (N, 6, 3)
    centres = corners[:, FACE_VERTICES].mean(2)  # (N, 6, 4, 3) -> (N, 6, 3)
    return corners, normals, centres


def shadow_quads(corners: np.ndarray) -> np.ndarray:
    """(N, 8, 3) corners -> (6 N, 4, 3): each face projected along LIGHT_DIR onto the ground z = 0."""
    flat = corners - np.maximum(corners[..., 2:3], 0.0) / LIGHT_DIR[2] * LIGHT_DIR  # (N, 8, 3)
    flat[..., 2] = 0.0
    return flat[:, FACE_VERTICES].reshape(-1, 4, 3)  # (N, 6, 4, 3) -> (6 N, 4, 3)


def glass_quads(corners: np.ndarray) -> np.ndarray:
    """(N, 8, 3) corners -> (N, 4, 4, 3) window-band quads on the side faces (SIDE_FACES order)."""
    face = corners[:, FACE_VERTICES[np.asarray(SIDE_FACES)]]  # (N, 4 faces, 4 corners, 3)
    b0, b1, t0 = face[:, :, 0], face[:, :, 1], face[:, :, 3]  # (N, 4, 3)
    along, up = b1 - b0, t0 - b0
    lo, hi = WINDOW_BAND
    s0, s1 = WINDOW_INSET, 1.0 - WINDOW_INSET
    params = [(s0, lo), (s1, lo), (s1, hi), (s0, hi)]
    return np.stack([b0 + s * along + t * up for s, t in params], 2)  # (N, 4, 4, 3)


@dataclasses.dataclass
class Ragged:
    """Ground polygons of different lengths, concatenated.

    Attributes:
        vertices: (V, 3) ego-frame vertices (z = 0) of every polygon, one polygon after the other.
        starts: (G,) index of each polygon's first vertex (every polygon has >= 3 vertices).
    """

    vertices: np.ndarray
    starts: np.ndarray

    @staticmethod
    def of(polygons: Sequence[np.ndarray]) -> Ragged:
        """From a list of (L, 2) polygons."""
        if not polygons:
            return Ragged(np.zeros((0, 3)), np.zeros(0, dtype=np.int64))
        lengths = np.array([len(p) for p in polygons], dtype=np.int64)
        flat = np.concatenate([np.asarray(p, dtype=np.float64) for p in polygons])  # (V, 2)
        return Ragged(np.concatenate([flat, np.zeros((len(flat), 1))], 1), np.cumsum(lengths) - lengths)

    def parts(self, points: np.ndarray | None = None) -> list[np.ndarray]:
        """The polygons of `points` (default: the vertices), an array laid out like the vertices."""
        points = self.vertices if points is None else points
        return np.split(points, self.starts[1:]) if len(self.starts) else []


def marking_polygons(scene: RenderScene) -> Ragged:
    """Painted pieces of every marking as ground strips MARKING_WIDTH wide: one polygon per solid line and one per
    dash (left edge forward, right edge back), mitred at the line's vertices and extended by half a width at both
    ends. Vectorised over all markings."""
    if not scene.markings:
        return Ragged.of([])
    start, end, new = _painted_pieces(scene)
    if len(start) == 0:
        return Ragged.of([])
    d = end - start
    d /= np.linalg.norm(d, axis=1, keepdims=True)  # (Q, 2) unit directions
    n = np.stack([-d[:, 1], d[:, 0]], -1)  # (Q, 2) left normals
    group = np.cumsum(new) - 1  # (Q,) strip of each piece
    last = np.r_[new[1:], True]  # the piece ends its strip
    bisector = n + np.roll(n, 1, axis=0)
    bisector /= np.maximum(np.linalg.norm(bisector, axis=1, keepdims=True), 1e-9)
    miter = 1.0 / np.maximum((bisector * n).sum(-1, keepdims=True), 0.5)
    half = MARKING_WIDTH / 2
    # vertices of strip g: the starts of its pieces, then the end of its last piece
    strips = int(group[-1]) + 1
    pos_start = np.arange(len(start)) + group
    pos_end = np.flatnonzero(last) + np.arange(strips) + 1
    points, normals = np.empty((len(start) + strips, 2)), np.empty((len(start) + strips, 2))
    points[pos_start] = start - np.where(new[:, None], d * half, 0.0)
    points[pos_end] = end[last] + d[last] * half
    normals[pos_start] = np.where(new[:, None], n, bisector * miter)
    normals[pos_end] = n[last]
    owner = np.empty(len(points), dtype=np.int64)
    owner[pos_start], owner[pos_end] = group, np.arange(strips)
    count = np.bincount(owner, minlength=strips)  # (G,) vertices per strip edge
    first = np.cumsum(count) - count
    local = np.arange(len(points)) - first[owner]
    out = np.empty((2 * len(points), 2))
    out[2 * first[owner] + local] = points + normals * half  # left edge, forward
    out[2 * first[owner] + 2 * count[owner] - 1 - local] = points - normals * half  # right edge, backward
    return Ragged(np.concatenate([out, np.zeros((len(out), 1))], 1), 2 * first)


def _painted_pieces(scene: RenderScene) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Painted pieces of all markings in order: start (Q, 2), end (Q, 2), and (Q,) True where a piece starts a new
    strip (a new marking, a new dash, or a gap)."""
    a, b, line, s0, s1 = _marking_segments(scene)
    dashed = np.asarray(scene.marking_dashed, dtype=bool)[line]
    # Dash k covers arc length [k P, k P + D]; a segment meets dashes floor(s0 / P) ... floor(s1 / P).
    k0 = np.floor(s0 / DASH_PERIOD).astype(np.int64)
    count = np.where(dashed, np.floor(s1 / DASH_PERIOD).astype(np.int64) - k0 + 1, 1)
    seg = np.repeat(np.arange(len(a)), count)  # (Q',) segment of each candidate piece
    k = np.where(dashed[seg], k0[seg] + np.arange(len(seg)) - np.repeat(np.cumsum(count) - count, count), 0)
    lo = np.where(dashed[seg], np.maximum(s0[seg], k * DASH_PERIOD), s0[seg])
    hi = np.where(dashed[seg], np.minimum(s1[seg], k * DASH_PERIOD + DASH_LENGTH), s1[seg])
    keep = hi - lo > 1e-6
    seg, lo, hi, k = seg[keep], lo[keep], hi[keep], k[keep]
    frac = lambda t: ((t - s0[seg]) / (s1[seg] - s0[seg]))[:, None]  # noqa: E731
    start = a[seg] + frac(lo) * (b[seg] - a[seg])
    end = a[seg] + frac(hi) * (b[seg] - a[seg])
    new = np.r_[True, (line[seg][1:] != line[seg][:-1]) | (k[1:] != k[:-1]) | (lo[1:] - hi[:-1] > 1e-6)]
    return start, end, new


def _marking_segments(scene: RenderScene) -> tuple[np.ndarray, ...]:
    """Every non-degenerate segment of every marking: start a (S, 2), end b (S, 2), marking index (S,), and the
    arc length of its start and end along the marking's full line (s0, s1: (S,), including marking_offset)."""
    lines = [np.asarray(m, dtype=np.float64) for m in scene.markings]
    points = np.concatenate(lines)  # (sum L, 2)
    owner = np.repeat(np.arange(len(lines)), [len(m) for m in lines])
    same = owner[:-1] == owner[1:]
    a, b, line = points[:-1][same], points[1:][same], owner[:-1][same]
    length = np.linalg.norm(b - a, axis=1)
    end = np.cumsum(length)
    start = end - length
    first = np.flatnonzero(np.r_[True, line[1:] != line[:-1]])  # each marking's first segment
    base = np.repeat(start[first], np.diff(np.r_[first, len(line)]))
    offset = np.zeros(len(lines)) if scene.marking_offset is None else np.asarray(scene.marking_offset, float)
    s0, s1 = start - base + offset[line], end - base + offset[line]
    ok = length > 1e-9
    return a[ok], b[ok], line[ok], s0[ok], s1[ok]
