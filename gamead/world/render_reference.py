"""A deliberately naive renderer with `render`'s output contract: every face of every box rasterised over the whole
image, no frustum or back-face culling. Slow on purpose: the benchmark's baseline and the tests' cross-check."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import cv2
import numpy as np

from gamead.types import CameraSet
from gamead.world.cameras import FIXED_SHIFT, CameraSpec, clip_near, fixed_point, project, to_camera
from gamead.world.render import (
    MARKING_COLOR,
    ROAD_COLOR,
    SHADOW_COLOR,
    CameraView,
    Prepared,
    render_rig,
)
from gamead.world.render_geometry import FACE_VERTICES, SIDE_FACES, BoxFace
from gamead.world.render_scene import RenderScene

# --- naive reference (benchmark baseline and cross-check) ---------------------------------------------------------


def _reference_camera(prep: Prepared, cam: CameraSpec) -> CameraView:
    """One camera, the simple way: no culling, one fillPoly per polygon, every face depth-tested over the image."""
    view = CameraView.background(cam)
    road = prep.road.parts(to_camera(prep.road.vertices, cam))
    marks = prep.markings.parts(to_camera(prep.markings.vertices, cam))
    shadows = list(to_camera(prep.shadow_quads, cam))
    layers = [(p, ROAD_COLOR) for p in road] + [(q, MARKING_COLOR) for q in marks]
    for poly, color in layers + [(q, SHADOW_COLOR) for q in shadows]:
        clipped = clip_near(poly)
        if len(clipped) >= 3:
            cv2.fillPoly(view.image, [fixed_point(project(clipped, cam))], color, cv2.LINE_AA, FIXED_SHIFT)
    f = cam.focal
    ray_x = (np.arange(cam.width) + 0.5 - cam.width / 2)[None, :] / f  # (1, W)
    ray_y = (np.arange(cam.height) + 0.5 - cam.height / 2)[:, None] / f  # (H, 1)
    corners = to_camera(prep.corners, cam)  # (N, 8, 3)
    normals = prep.face_normals @ cam.rotation()  # (N, 6, 3)
    centres = to_camera(prep.face_centres, cam)  # (N, 6, 3)
    for b in range(len(corners)):
        for face in BoxFace:
            normal, offset = normals[b, face], float(normals[b, face] @ centres[b, face])
            body = clip_near(corners[b, FACE_VERTICES[face]])
            if len(body) < 3:
                continue
            denom = normal[0] * ray_x + normal[1] * ray_y + normal[2]  # (H, W)
            safe = np.where(np.abs(denom) > 1e-9, denom, 1e-9)
            z = np.clip(offset / safe, body[:, 2].min(), body[:, 2].max()).astype(np.float32)
            _reference_fill(view, _Fill(b, z, body, prep.face_colors[b, face], strict=True), cam)
            if face < len(SIDE_FACES) and prep.has_glass[b]:
                glass = clip_near(to_camera(prep.glass_quads[b, face], cam))
                if len(glass) >= 3:
                    _reference_fill(view, _Fill(b, z, glass, prep.glass_colors[b, face], strict=False), cam)
    return view.finish()


@dataclasses.dataclass
class _Fill:
    """One polygon of box `box` to depth-test: z (H, W) its plane's depth at every pixel centre, poly (L, 3) in camera
    coordinates, color (3,) RGB; strict False lets it pass at equal depth (glass bands share the body's plane)."""

    box: int
    z: np.ndarray
    poly: np.ndarray
    color: np.ndarray
    strict: bool


def _reference_fill(view: CameraView, fill: _Fill, cam: CameraSpec) -> None:
    """Full-image mask of one polygon, depth-tested; the pixels it wins take its colour, depth and box."""
    mask = np.zeros(view.depth.shape, dtype=np.uint8)
    cv2.fillPoly(mask, [fixed_point(project(fill.poly, cam))], 1, cv2.LINE_8, FIXED_SHIFT)  # type: ignore[call-overload]
    hit = (mask > 0) & ((fill.z < view.depth) if fill.strict else (fill.z <= view.depth))
    view.depth[hit] = fill.z[hit]
    view.image[hit] = np.round(fill.color).astype(np.uint8)
    view.owner[hit] = fill.box


def render_reference_visibility(
    scene: RenderScene, rig: Sequence[CameraSpec], depth: bool = False
) -> tuple[CameraSet, np.ndarray]:
    """Same output contract as `render.render_visibility` (CameraSet, visible pixels (V, N)), drawn naively."""
    return render_rig(scene, rig, depth, _reference_camera)


def render_reference(scene: RenderScene, rig: Sequence[CameraSpec], depth: bool = False) -> CameraSet:
    """Same output contract as `render`, drawn naively (no frustum or back-face culling, one full-image depth test
    per face). Slow on purpose: the benchmark's baseline and the tests' cross-check."""
    return render_reference_visibility(scene, rig, depth)[0]
