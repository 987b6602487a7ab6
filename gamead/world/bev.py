"""A bird's-eye view of a render scene: road, markings and boxes from above, with the ego and the cameras' views."""

from __future__ import annotations

import math
from collections.abc import Sequence

import cv2
import numpy as np

from gamead import geometry
from gamead.types import EGO_LENGTH, EGO_WIDTH
from gamead.world.cameras import FIXED_SHIFT, CameraSpec, fixed_point
from gamead.world.render import (
    GROUND_COLOR,
    MARKING_COLOR,
    ROAD_COLOR,
    SIDEWALK_COLOR,
    base_colors,
    prepare,
)
from gamead.world.render_scene import RenderScene

# --- bird's-eye view ----------------------------------------------------------------------------------------------

BEV_EGO_COLOR = (230, 60, 50)
"""RGB of the ego box in render_bev."""
BEV_OUTLINE = (20, 20, 20)
"""RGB of box outlines and heading ticks in render_bev."""


def _bev_pixels(points: np.ndarray, extent: float, size: int) -> np.ndarray:
    """Ego points (..., 2) -> continuous BEV pixel coordinates (..., 2) = (column, row); x up, y left."""
    scale = size / (2 * extent)
    return np.stack([(extent - points[..., 1]) * scale, (extent - points[..., 0]) * scale], -1)


def render_bev(
    scene: RenderScene, extent: float = 40.0, size: int = 400, rig: Sequence[CameraSpec] | None = None
) -> np.ndarray:
    """(size, size, 3) uint8 RGB top view of |x|, |y| <= extent around the ego, x (forward) up, y (left) left.

    Road, markings and boxes in their render colours (outlined, with a tick towards the front); the ego box in red
    at the origin; with `rig`, each camera's field of view as a wedge of two 8 m rays.
    """
    scene.validate()
    if extent <= 0 or size < 1:
        raise ValueError(f"render_bev: extent must be > 0 and size >= 1, got extent={extent}, size={size}")
    prep = prepare(scene)
    image = np.empty((size, size, 3), dtype=np.uint8)
    image[:] = GROUND_COLOR
    px = lambda pts: fixed_point(_bev_pixels(pts, extent, size))  # noqa: E731
    for polygons, color in (
        (scene.sidewalk_polygons, SIDEWALK_COLOR),
        (scene.road_polygons, ROAD_COLOR),
        (scene.paint_polygons, MARKING_COLOR),
    ):
        if polygons:
            cv2.fillPoly(
                image, [px(np.asarray(p, dtype=np.float64)) for p in polygons], color, cv2.LINE_AA, FIXED_SHIFT
            )
    if len(prep.markings.starts):
        cv2.fillPoly(image, [px(p[:, :2]) for p in prep.markings.parts()], MARKING_COLOR, cv2.LINE_AA, FIXED_SHIFT)
    boxes = np.asarray(scene.boxes, dtype=np.float64)
    colors = base_colors(scene, len(boxes))
    for corners, color in zip(prep.corners[:, :4, :2], colors):
        _bev_box(image, px(corners), (int(color[0]), int(color[1]), int(color[2])))
    ego = geometry.box_corners(np.array([0.0, 0.0, EGO_LENGTH, EGO_WIDTH, 0.0]))
    _bev_box(image, px(ego), BEV_EGO_COLOR)
    for cam in rig or ():
        _bev_frustum(image, cam, px)
    return image


def _bev_box(image: np.ndarray, corners_px: np.ndarray, color: tuple[int, int, int]) -> None:
    """Filled box with an outline and a tick from the centre to the middle of the front edge (corners 0 and 3)."""
    cv2.fillPoly(image, [corners_px], color, cv2.LINE_AA, FIXED_SHIFT)
    cv2.polylines(image, [corners_px], True, BEV_OUTLINE, 1, cv2.LINE_AA, FIXED_SHIFT)
    centre = corners_px.mean(0).round().astype(np.int32)
    front = ((corners_px[0] + corners_px[3]) / 2).round().astype(np.int32)
    cv2.line(image, tuple(int(v) for v in centre), tuple(int(v) for v in front), BEV_OUTLINE, 1, cv2.LINE_AA, 4)


def _bev_frustum(image: np.ndarray, cam: CameraSpec, px) -> None:
    half = math.radians(cam.fov) / 2
    origin = np.array([cam.x, cam.y])
    rays = [origin + 8.0 * np.array([math.cos(cam.yaw + a), math.sin(cam.yaw + a)]) for a in (-half, half)]
    o = tuple(int(v) for v in px(origin))
    for ray in rays:
        cv2.line(image, o, tuple(int(v) for v in px(ray)), (250, 250, 120), 1, cv2.LINE_AA, FIXED_SHIFT)
