"""What the renderer (render.py) draws: a `RenderScene`, all in the canonical ego frame of a keyframe (metres).

scene.py builds one from a Frame and the world's road geometry; render_geometry.py turns it into the 3-D geometry the
cameras share; render.py, render_reference.py and bev.py draw it.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from gamead.types import BoxIndex


@dataclasses.dataclass
class RenderScene:
    """What the renderer draws; all geometry in the canonical ego frame of the keyframe (metres).

    Attributes:
        road_polygons: each (L, 2), L >= 3: a closed ground polygon of drivable road surface (may be concave).
        markings: each (L, 2), L >= 2: a painted line on the road (lane line, edge line), as a polyline.
        marking_dashed: one bool per marking; dashed lines paint DASH_LENGTH of every DASH_PERIOD metres.
        boxes: (N, 7) types.BoxIndex layout (x, y, z = box centre, l, w, h, yaw).
        box_colors: (N, 3) uint8 RGB; None -> deterministic colours from box_ids.
        box_ids: (N,) int track ids (stable colour per vehicle); None -> the row index.
        marking_offset: optional, one float per marking: the arc length (m) of the marking's first point along its
            full line, so that dashes stay fixed in the world when lines are cropped differently per keyframe.
        sidewalk_polygons: each (L, 2), L >= 3: ground polygons of sidewalk, drawn before the road.
        paint_polygons: each (L, 2), L >= 3: painted ground polygons (crosswalk stripes), drawn after the road.
    """

    road_polygons: list[np.ndarray]
    markings: list[np.ndarray]
    marking_dashed: list[bool]
    boxes: np.ndarray
    box_colors: np.ndarray | None = None
    box_ids: np.ndarray | None = None
    marking_offset: list[float] | None = None
    sidewalk_polygons: list[np.ndarray] = dataclasses.field(default_factory=list)
    paint_polygons: list[np.ndarray] = dataclasses.field(default_factory=list)

    def validate(self) -> RenderScene:
        """Check every field's shape and finiteness; raise ValueError naming the field. Returns self."""
        for i, poly in enumerate(self.road_polygons):
            _check_points(f"RenderScene.road_polygons[{i}]", poly, 3)
        for name in ("sidewalk_polygons", "paint_polygons"):
            for i, poly in enumerate(getattr(self, name)):
                _check_points(f"RenderScene.{name}[{i}]", poly, 3)
        for i, line in enumerate(self.markings):
            _check_points(f"RenderScene.markings[{i}]", line, 2)
        if len(self.marking_dashed) != len(self.markings):
            raise ValueError(
                f"RenderScene.marking_dashed: expected one bool per marking ({len(self.markings)}), "
                f"got {len(self.marking_dashed)}"
            )
        if self.marking_offset is not None and len(self.marking_offset) != len(self.markings):
            raise ValueError(
                f"RenderScene.marking_offset: expected one float per marking ({len(self.markings)}), "
                f"got {len(self.marking_offset)}"
            )
        boxes = np.asarray(self.boxes)
        if boxes.ndim != 2 or boxes.shape[1] != len(BoxIndex):
            raise ValueError(f"RenderScene.boxes: expected shape (N, {len(BoxIndex)}), got {boxes.shape}")
        if not np.isfinite(boxes).all():
            raise ValueError("RenderScene.boxes: contains NaN or infinite values")
        n = boxes.shape[0]
        if self.box_colors is not None and np.shape(self.box_colors) != (n, 3):
            raise ValueError(f"RenderScene.box_colors: expected shape ({n}, 3), got {np.shape(self.box_colors)}")
        if self.box_ids is not None and np.shape(self.box_ids) != (n,):
            raise ValueError(f"RenderScene.box_ids: expected shape ({n},), got {np.shape(self.box_ids)}")
        return self


def _check_points(name: str, points: np.ndarray, min_points: int) -> None:
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < min_points:
        raise ValueError(f"{name}: expected shape (L, 2) with L >= {min_points}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: contains NaN or infinite values")
