"""A hand-built scene for the renderer: a four-way intersection with traffic (benchmark, tests, docs).

Used by bench/render_speed.py (a typical scene: ~30 vehicles, ~20 road polygons, ~40 markings),
tests/world/test_render.py and, when the world is unavailable, experiments/world/world_frame.py.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from gamead import geometry
from gamead.world.render import RenderScene

LANE_WIDTH = 3.5
"""Metres, lane width of example_scene's roads."""


def example_scene(seed: int = 0, num_vehicles: int = 30, arm_length: float = 80.0) -> RenderScene:
    """A hand-built four-way intersection 25 m ahead of the ego, two lanes each way on both roads.

    About 21 road polygons (each arm in 4 pieces, the junction box, 4 corner fillets), about 44 markings (centre
    lines, dashed lane dividers, edge lines, stop lines; long lines split in two with `marking_offset` so the dashes
    run on) and `num_vehicles` cars, vans and a few trucks queued in the lanes and crossing the junction. The ego
    sits at the origin driving +x in the inner lane of the right-hand carriageway.
    """
    rng = np.random.default_rng(seed)
    centre = np.array([25.0, LANE_WIDTH / 2])  # the ego's lane is the inner inbound lane of the -x arm
    half = 2 * LANE_WIDTH
    polygons: list[np.ndarray] = []
    markings: list[np.ndarray] = []
    dashed: list[bool] = []
    offsets: list[float] = []
    for k in range(4):
        _add_arm(centre, k * math.pi / 2, half, arm_length, polygons, markings, dashed, offsets)
    polygons.append(centre + np.array([[half, half], [-half, half], [-half, -half], [half, -half]]))
    for k in range(4):
        polygons.append(centre + geometry.rotate(_fillet(half), k * math.pi / 2))
    boxes, ids = _example_vehicles(rng, centre, half, arm_length, num_vehicles)
    return RenderScene(
        road_polygons=polygons,
        markings=markings,
        marking_dashed=dashed,
        boxes=boxes,
        box_ids=ids,
        marking_offset=offsets,
    )


def _add_arm(
    centre: np.ndarray,
    angle: float,
    half: float,
    length: float,
    polygons: list[np.ndarray],
    markings: list[np.ndarray],
    dashed: list[bool],
    offsets: list[float],
) -> None:
    """One road arm leaving the junction along `angle`: 4 surface pieces and its painted lines."""
    pieces = np.linspace(half, half + length, 5)
    for a, b in itertools.pairwise(pieces):
        quad = np.array([[a, half], [b, half], [b, -half], [a, -half]])
        polygons.append(centre + geometry.rotate(quad, angle))
    mid = (half + half + length) / 2
    lines = [(0.0, False), (LANE_WIDTH, True), (-LANE_WIDTH, True), (half - 0.3, False), (-half + 0.3, False)]
    for lateral, is_dashed in lines:
        for a, b in ((half, mid), (mid, half + length)):
            pts = np.stack([np.linspace(a, b, 6), np.full(6, lateral)], -1)
            markings.append(centre + geometry.rotate(pts, angle))
            dashed.append(is_dashed)
            offsets.append(a - half)
    stop = np.array([[half + 0.5, 0.0], [half + 0.5, half - 0.3]])  # across the inbound lanes (left of outbound)
    markings.append(centre + geometry.rotate(stop, angle))
    dashed.append(False)
    offsets.append(0.0)


def _fillet(half: float, radius: float = 5.0, points: int = 6) -> np.ndarray:
    """Corner fillet between the +x and +y arms: the area between the two road edges and a quarter circle."""
    theta = np.linspace(-math.pi / 2, -math.pi, points)
    arc = np.stack([half + radius + radius * np.cos(theta), half + radius + radius * np.sin(theta)], -1)
    return np.concatenate([[[half, half]], arc], 0)


def _example_vehicles(
    rng: np.random.Generator, centre: np.ndarray, half: float, length: float, count: int
) -> tuple[np.ndarray, np.ndarray]:
    """Vehicles on lane slots 15 +- 1.5 m apart (no two overlap), two crossing the junction, none within 9 m of the
    ego; returns (count, 7) boxes and (count,) ids."""
    slots = [(centre + np.array([-lat, 0.0]), -math.pi / 2, False) for lat in (LANE_WIDTH / 2, 3 * LANE_WIDTH / 2)]
    for k in range(4):
        angle = k * math.pi / 2
        for lateral in (LANE_WIDTH / 2, 3 * LANE_WIDTH / 2, -LANE_WIDTH / 2, -3 * LANE_WIDTH / 2):
            heading = angle + (math.pi if lateral > 0 else 0.0)  # right-hand traffic: inbound left of outward
            first = half + (9.0 if k == 3 and lateral < 0 else 3.0)  # clear of the two crossing cars
            for s in np.arange(first, half + length - 5, 15.0):
                pos = np.array([s + rng.uniform(-1.5, 1.5), lateral])
                slots.append((centre + geometry.rotate(pos, angle), heading, True))
    slots = [slot for slot in slots if np.hypot(*slot[0]) > 9.0]
    chosen = np.concatenate([[0, 1], 2 + rng.choice(len(slots) - 2, size=max(count - 2, 0), replace=False)])
    boxes = []
    for i in chosen[:count]:
        (x, y), yaw, may_be_big = slots[i]
        if may_be_big and rng.uniform() < 0.15:
            size = (rng.uniform(8.0, 11.0), 2.5, rng.uniform(3.0, 3.6))
        else:
            size = (rng.uniform(4.1, 5.0), rng.uniform(1.75, 2.0), rng.uniform(1.45, 1.9))
        yaw = geometry.wrap_angle(yaw + rng.uniform(-0.03, 0.03))
        boxes.append([x, y, size[2] / 2, *size, yaw])
    ids = rng.permutation(1000)[: len(boxes)]
    return np.asarray(boxes, dtype=np.float64).reshape(-1, 7), ids.astype(np.int64)
