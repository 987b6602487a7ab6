"""The renderer's view of a world keyframe: lane surfaces, painted lines and agent boxes near the ego, in its frame.

Each class is drawn in a look of its own (class_colors): cars and trucks in the vehicle palette (render.vehicle_colors),
buses yellow, construction vehicles amber, trailers grey, motorcycles dark red, bicycles blue, traffic cones orange,
barriers red, pedestrians in clothes colours (and as tall, thin boxes without a window band); with a crowd
(crowd.py), sidewalks in paving grey, parking bands as road and crosswalks as zebra stripes.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np

from gamead import geometry
from gamead.types import AGENT_CLASSES, CameraSet, Frame
from gamead.world import render
from gamead.world.cameras import CameraSpec
from gamead.world.families import WorldConfig
from gamead.world.maps import RoadGeometry
from gamead.world.render_scene import RenderScene

_C = {name: i for i, name in enumerate(AGENT_CLASSES)}
CLASS_COLORS: dict[int, tuple[int, int, int]] = {
    _C["bus"]: (222, 182, 40),
    _C["construction_vehicle"]: (240, 160, 0),
    _C["trailer"]: (132, 132, 138),
    _C["motorcycle"]: (140, 24, 30),
    _C["bicycle"]: (36, 96, 170),
    _C["traffic_cone"]: (246, 112, 18),
    _C["barrier"]: (206, 52, 40),
}
"""RGB per class drawn in one colour (cars and trucks use the vehicle palette, pedestrians CLOTHES)."""
CLOTHES = np.array([[42, 52, 96], [128, 34, 34], [34, 86, 46], [204, 192, 170], [62, 62, 66], [150, 110, 60]])
"""Pedestrian colours, one per track id."""


def class_colors(classes: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 RGB per box from its class and track id (see the module docstring)."""
    out = render.vehicle_colors(ids).astype(np.uint8)
    for cls, color in CLASS_COLORS.items():
        out[classes == cls] = color
    walkers = classes == _C["pedestrian"]
    out[walkers] = CLOTHES[np.asarray(ids)[walkers] % len(CLOTHES)]
    return out


def zebra(outline: np.ndarray, stripe: float = 0.5, period: float = 1.0) -> list[np.ndarray]:
    """Stripe polygons (4, 2) of a crosswalk outline (4, 2) = near-left, near-right, far-right, far-left corners."""
    near, far = 0.5 * (outline[0] + outline[1]), 0.5 * (outline[2] + outline[3])
    half = 0.5 * (outline[1] - outline[0])
    length = float(np.linalg.norm(far - near))
    u = (far - near) / max(length, 1e-9)
    out = []
    for a in np.arange(0.25, length - stripe, period):
        c0, c1 = near + a * u, near + (a + stripe) * u
        out.append(np.stack([c0 - half, c0 + half, c1 + half, c1 - half]))
    return out


def render_scene(frame: Frame, geom: RoadGeometry, cfg: WorldConfig) -> RenderScene:
    """A RenderScene of a frame: lane surfaces and lines within render_radius, agent boxes, in the ego frame."""
    pose = frame.ego_pose
    polygons, markings, dashed = [], [], []
    r2 = cfg.render_radius**2
    for polygon, centre in zip(geom.lane_polygons, geom.lane_centres, strict=True):
        local_centre = geometry.to_frame(centre, pose)
        near = (local_centre**2).sum(-1) <= r2
        if not near.any():
            continue
        idx = np.flatnonzero(near)
        a, b = max(idx[0] - 1, 0), min(idx[-1] + 2, len(centre))
        m = len(centre)
        left, right = polygon[:m][a:b], polygon[m:][::-1][a:b]
        polygons.append(geometry.to_frame(np.concatenate([left, right[::-1]]), pose))
    offsets = []
    for line, is_dashed in zip(geom.lines, geom.line_dashed, strict=True):
        local = geometry.to_frame(line, pose)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
        inside = (local**2).sum(-1) <= r2
        edges = np.flatnonzero(np.diff(np.concatenate([[0], inside.astype(np.int8), [0]])))
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            if b - a > 1:
                markings.append(local[a:b])
                dashed.append(bool(is_dashed))
                offsets.append(float(arc[a]))  # dashes stay put in the world from keyframe to keyframe
    keep = drawn_agents(frame, cfg)
    near = functools.partial(_near_polygons, pose=pose, r2=r2)
    return RenderScene(
        road_polygons=polygons + near(geom.parking),
        markings=markings,
        marking_dashed=dashed,
        boxes=frame.agent_boxes[keep],
        box_ids=frame.agent_track_id[keep],
        box_colors=class_colors(frame.agent_class[keep], frame.agent_track_id[keep]),
        marking_offset=offsets,
        sidewalk_polygons=near(geom.sidewalks),
        paint_polygons=[stripe for c in near(geom.crossings) for stripe in zebra(c)],
    )


def drawn_agents(frame: Frame, cfg: WorldConfig) -> np.ndarray:
    """(N_agents,) bool: the frame's agents within render_radius of the ego, the boxes of render_scene (in order)."""
    return (frame.agent_boxes[:, :2] ** 2).sum(-1) <= cfg.render_radius**2


def _near_polygons(polygons: Sequence[np.ndarray], pose: np.ndarray, r2: float) -> list[np.ndarray]:
    """The global polygons with a vertex within sqrt(r2) m of the ego, in its frame."""
    local = [geometry.to_frame(p, pose) for p in polygons]
    return [p for p in local if ((p**2).sum(-1) <= r2).any()]


def render_cameras(frame: Frame, geom: RoadGeometry, cfg: WorldConfig, rig: Sequence[CameraSpec]) -> CameraSet:
    """Render the cameras of `rig` (e.g. cameras.nuscenes_rig) for a frame (render.render)."""
    return render.render(render_scene(frame, geom, cfg), rig)


def render_visible(
    frame: Frame, geom: RoadGeometry, cfg: WorldConfig, rig: Sequence[CameraSpec], depth: bool = False
) -> tuple[CameraSet, np.ndarray]:
    """render_cameras (with depth if asked), and (N_agents,) int64 pixels of each frame agent that can be seen, summed
    over the cameras (render.render_visibility); 0 for agents beyond render_radius (not drawn)."""
    cams, counts = render.render_visibility(render_scene(frame, geom, cfg), rig, depth)  # counts (V, N_drawn)
    visible = np.zeros(len(frame.agent_boxes), dtype=np.int64)
    visible[drawn_agents(frame, cfg)] = counts.sum(0)
    return cams, visible
