"""Multi-camera pinhole renderer for the embedded world.

Draws synthetic camera images from a scene given in the canonical ego frame (x forward, y left, z up): a sky gradient,
a flat ground plane, road surface polygons and painted lane markings on it, vehicles as shaded cuboids with a darker
window band, and the shadows they cast on the ground. The scene it draws is a `RenderScene` (render_scene.py), the
cameras and their rig are in cameras.py (nuScenes-like: Bench2Drive's six-camera rig), the per-scene 3-D geometry
(boxes, window bands, shadows, marking strips) in render_geometry.py.

Conventions
- Cameras are level (yaw only), with OpenCV camera axes: x right, y down, z forward (`CameraSpec.sensor2ego`).
- Pixels: pixel (row i, column j) covers [j, j + 1) x [i, i + 1) in image coordinates, so its centre is (j + 0.5,
  i + 0.5) and the principal point of a W x H camera is (W / 2, H / 2). A point that projects to (u, v) through
  `CameraSet.lidar2img` is drawn at pixel (floor(v), floor(u)).
- Occlusion: ground layers (road, markings, shadows) are painted first, in order; vehicles are drawn over them with a
  per-pixel depth test (the depth of each face is exact at the pixel centre: 1/z is affine on a plane). Polygons are
  clipped against the near plane, so geometry straddling or behind a camera is correct.
- Depth: metric z along the camera axis, 0 for sky (the `CameraSet.depth` convention).
- Visibility: an id buffer beside the z-buffer records which scene box owns each pixel after the depth test
  (`CameraView.owner`); `render_visibility` returns, with the CameraSet, how many pixels each box owns per camera.

Everything is vectorised with numpy and cv2.fillPoly; the Python loops run over polygons and visible boxes, never
over pixels. render_reference.py is a deliberately naive version (every face of every box rasterised over the whole
image, no culling) used as a correctness cross-check and as the benchmark baseline; bev.py draws the scene from above.
A hand-built test scene lives in gamead/testing/render_example.py.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math
from collections.abc import Callable, Sequence

import cv2
import numpy as np

from gamead.types import BoxIndex, CameraSet
from gamead.world.cameras import (
    FIXED_SHIFT,
    NEAR,
    CameraSpec,
    clip_near,
    fixed_point,
    frustum_outside,
    outside_planes,
    project,
    to_camera,
)
from gamead.world.render_geometry import (
    FACE_VERTICES,
    LIGHT_DIR,
    SIDE_FACES,
    WINDOW_MIN_LENGTH,
    Ragged,
    box_geometry,
    glass_quads,
    marking_polygons,
    shadow_quads,
)
from gamead.world.render_scene import RenderScene

# --- look -------------------------------------------------------------------------------------------------------------

SKY_TOP = np.array([78, 128, 200], dtype=np.float32)
"""RGB at the zenith."""
SKY_HORIZON = np.array([196, 212, 228], dtype=np.float32)
"""RGB at the horizon; also the fog colour, so the far ground fades into the sky."""
GROUND_COLOR = (96, 112, 66)
"""RGB of the ground outside the road (grass and earth)."""
ROAD_COLOR = (78, 78, 82)
"""RGB of the drivable road surface."""
MARKING_COLOR = (232, 232, 222)
"""RGB of painted lane markings (and crosswalk stripes)."""
SIDEWALK_COLOR = (168, 164, 156)
"""RGB of sidewalks (paving)."""
GLASS_COLOR = np.array([34, 44, 58], dtype=np.float32)
"""RGB of the window band on vehicle sides (before shading)."""
SHADOW_COLOR = (44, 44, 48)
"""RGB of the shadows the boxes cast on the ground (along -LIGHT_DIR)."""
VEHICLE_PALETTE = np.array(
    [
        [228, 228, 226],  # white
        [172, 174, 178],  # silver
        [38, 38, 42],  # black
        [104, 106, 110],  # grey
        [168, 32, 30],  # red
        [36, 62, 142],  # blue
        [24, 36, 82],  # dark blue
        [42, 92, 54],  # green
        [212, 172, 44],  # yellow
        [112, 82, 52],  # brown
        [204, 188, 152],  # beige
        [220, 110, 30],  # orange
    ],
    dtype=np.float32,
)
"""Base vehicle colours; each vehicle picks one (with PALETTE_WEIGHTS) from its id and adds a small per-id jitter."""
PALETTE_WEIGHTS = np.array([0.22, 0.14, 0.18, 0.14, 0.09, 0.09, 0.04, 0.03, 0.01, 0.02, 0.03, 0.01])
"""How common each palette colour is (white, black, grey and silver dominate real traffic)."""
COLOR_JITTER = 14.0
"""Half-range of the per-vehicle colour jitter (RGB units)."""
AMBIENT = 0.42
"""Shading = AMBIENT + DIFFUSE * max(0, normal . LIGHT_DIR)."""
DIFFUSE = 0.58
FOG_DISTANCE = 260.0
"""Metres; a surface at depth z keeps exp(-z / FOG_DISTANCE) of its colour and takes the rest from SKY_HORIZON."""


def vehicle_colors(ids: np.ndarray) -> np.ndarray:
    """(N,) int ids -> (N, 3) uint8 RGB: a palette colour plus a small jitter, both from a hash of the id."""
    h = _mix64(np.asarray(ids, dtype=np.int64).astype(np.uint64))
    u = (h >> np.uint64(40)).astype(np.float64) / float(1 << 24)  # (N,) uniform in [0, 1)
    pick = np.searchsorted(np.cumsum(PALETTE_WEIGHTS) / PALETTE_WEIGHTS.sum(), u, side="right")
    base = VEHICLE_PALETTE[np.minimum(pick, len(VEHICLE_PALETTE) - 1)]  # (N, 3)
    jitter = np.stack([(h >> np.uint64(8 * (k + 1))) & np.uint64(255) for k in range(3)], -1).astype(np.float32)
    out = base + (jitter / 255.0 * 2.0 - 1.0) * COLOR_JITTER
    return np.clip(out, 0, 255).astype(np.uint8)


def _mix64(x: np.ndarray) -> np.ndarray:
    """SplitMix64 finaliser on uint64 arrays (wrapping arithmetic): a deterministic, well-spread hash."""
    x = x + np.uint64(0x9E3779B97F4A7C15)
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


# --- per-scene preparation (shared by all cameras) ----------------------------------------------------------------


@dataclasses.dataclass
class Prepared:
    """Scene geometry in 3D, ego frame, computed once per render call.

    Attributes:
        road: the road surface polygons; markings: the painted strips (marking_polygons).
        corners: (N, 8, 3) box corners; face_normals (N, 6, 3) outward; face_centres (N, 6, 3).
        face_colors: (N, 6, 3) float32 shaded RGB; glass_colors (N, 4, 3) for the side faces' window bands.
        glass_quads: (N, 4, 4, 3) window-band quads on the four side faces (SIDE_FACES order).
        has_glass: (N,) bool, the box is long enough for a window band.
        shadow_quads: (6 N, 4, 3) every face of every box projected along the light onto the ground (their union
            is the box's shadow).
    """

    road: Ragged
    markings: Ragged
    sidewalks: Ragged
    paint: Ragged
    corners: np.ndarray
    face_normals: np.ndarray
    face_centres: np.ndarray
    face_colors: np.ndarray
    glass_quads: np.ndarray
    glass_colors: np.ndarray
    has_glass: np.ndarray
    shadow_quads: np.ndarray


def prepare(scene: RenderScene) -> Prepared:
    boxes = np.asarray(scene.boxes, dtype=np.float64)
    corners, normals, centres = box_geometry(boxes)
    base = base_colors(scene, boxes.shape[0])
    shade = AMBIENT + DIFFUSE * np.clip(normals @ LIGHT_DIR, 0.0, None)  # (N, 6)
    face_colors = base[:, None, :] * shade[..., None]  # (N, 6, 3)
    side = np.asarray(SIDE_FACES)
    glass_colors = GLASS_COLOR * (0.7 + 0.6 * shade[:, side, None])  # (N, 4, 3)
    return Prepared(
        road=Ragged.of(scene.road_polygons),
        markings=marking_polygons(scene),
        sidewalks=Ragged.of(scene.sidewalk_polygons),
        paint=Ragged.of(scene.paint_polygons),
        corners=corners,
        face_normals=normals,
        face_centres=centres,
        face_colors=face_colors.astype(np.float32),
        glass_quads=glass_quads(corners),
        glass_colors=np.clip(glass_colors, 0, 255).astype(np.float32),
        has_glass=boxes[:, BoxIndex.LENGTH] >= WINDOW_MIN_LENGTH,
        shadow_quads=shadow_quads(corners),
    )


def base_colors(scene: RenderScene, n: int) -> np.ndarray:
    if scene.box_colors is not None:
        return np.asarray(scene.box_colors, dtype=np.float32).reshape(n, 3)
    ids = np.arange(n) if scene.box_ids is None else np.asarray(scene.box_ids)
    return vehicle_colors(ids).astype(np.float32)


# --- per-camera background ----------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=16)
def sky_and_ground(width: int, height: int, focal: float, cam_height: float) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) uint8 sky gradient above the horizon and ground below; (H, W) float32 depth of the ground plane
    (inf for sky). Read-only arrays, shared between calls."""
    rows = np.arange(height) + 0.5 - height / 2  # (H,) pixel-centre offset below the horizon
    elevation = np.arctan2(-rows, focal) / (math.pi / 2)  # (H,) in (-1, 1), > 0 above the horizon
    t = np.clip(elevation, 0.0, 1.0) ** 0.6
    sky = SKY_HORIZON + (SKY_TOP - SKY_HORIZON) * t[:, None]  # (H, 3)
    colors = np.where((rows > 0)[:, None], np.asarray(GROUND_COLOR, dtype=np.float32), sky)
    image = np.broadcast_to(colors[:, None, :], (height, width, 3)).round().astype(np.uint8)
    with np.errstate(divide="ignore"):
        depth = np.where(rows > 0, focal * cam_height / np.where(rows > 0, rows, 1.0), np.inf)
    depth_image = np.broadcast_to(depth[:, None], (height, width)).astype(np.float32)
    image.setflags(write=False)
    depth_image.setflags(write=False)
    return image, depth_image


# --- drawing ------------------------------------------------------------------------------------------------------


def _draw_polygons(image: np.ndarray, polygons: Ragged, color: tuple[int, int, int], cam: CameraSpec) -> None:
    """Fill ground polygons that can be seen (clipped to the near plane where they cross it), one cv2.fillPoly call."""
    if len(polygons.starts) == 0:
        return
    pts = to_camera(polygons.vertices, cam)  # (V, 3)
    starts = polygons.starts
    zmin = np.minimum.reduceat(pts[:, 2], starts)
    hidden = np.logical_and.reduceat(outside_planes(pts, cam), starts, axis=0).any(-1)  # (G,)
    pix = fixed_point(project(pts, cam))
    bounds = np.append(starts, len(pts))
    contours = []
    for k in np.flatnonzero(~hidden):
        lo, hi = bounds[k], bounds[k + 1]
        if zmin[k] >= NEAR:
            contours.append(pix[lo:hi])
            continue
        clipped = clip_near(pts[lo:hi])
        if len(clipped) >= 3:
            contours.append(fixed_point(project(clipped, cam)))
    if contours:
        cv2.fillPoly(image, contours, color, cv2.LINE_AA, FIXED_SHIFT)


def _draw_quads(image: np.ndarray, quads: np.ndarray, color: tuple[int, int, int], cam: CameraSpec) -> None:
    """Fill the ground quads (Q, 4, 3) that can be seen, clipped to the near plane, in one cv2.fillPoly call."""
    if len(quads) == 0:
        return
    pts = to_camera(quads, cam)  # (Q, 4, 3)
    pts = pts[~frustum_outside(pts, cam)]
    front = (pts[..., 2] >= NEAR).all(-1)
    contours = list(fixed_point(project(pts[front], cam)))
    for quad in pts[~front]:
        clipped = clip_near(quad)
        if len(clipped) >= 3:
            contours.append(fixed_point(project(clipped, cam)))
    if contours:
        cv2.fillPoly(image, contours, color, cv2.LINE_AA, FIXED_SHIFT)


@dataclasses.dataclass
class _CameraBoxes:
    """Boxes of one camera that survive frustum culling, nearest first, in camera coordinates.

    Attributes:
        index: (M,) rows into the scene's boxes.
        corners: (M, 8, 3); glass: (M, 4, 4, 3) window bands; pixels (M, 8, 2) and glass_pixels (M, 4, 4, 2) their
            projections (valid where in_front).
        in_front: (M,) every corner is in front of the near plane (no clipping needed).
        normals: (M, 6, 3); offsets (M, 6): face planes n . p = d (d < 0: the face is turned towards the camera).
        zrange: (M, 6, 2) each face's camera-z range (lower end at least NEAR).
    """

    index: np.ndarray
    corners: np.ndarray
    glass: np.ndarray
    pixels: np.ndarray
    glass_pixels: np.ndarray
    in_front: np.ndarray
    normals: np.ndarray
    offsets: np.ndarray
    zrange: np.ndarray


def _camera_boxes(prep: Prepared, cam: CameraSpec) -> _CameraBoxes:
    """Frustum-cull the boxes and turn the rest into camera coordinates, with projections and face planes."""
    corners = to_camera(prep.corners, cam)  # (N, 8, 3)
    keep = np.flatnonzero(~frustum_outside(corners, cam))
    order = keep[np.argsort(corners[keep, :, 2].min(1))]  # nearest first: fewer depth-test writes
    corners = corners[order]
    glass = to_camera(prep.glass_quads[order], cam)  # (M, 4, 4, 3)
    normals = prep.face_normals[order] @ cam.rotation()  # (M, 6, 3) in camera axes
    centres = to_camera(prep.face_centres[order], cam)  # (M, 6, 3)
    face_z = corners[:, FACE_VERTICES, 2]  # (M, 6, 4)
    return _CameraBoxes(
        index=order,
        corners=corners,
        glass=glass,
        pixels=project(corners, cam),
        glass_pixels=project(glass, cam),
        in_front=(corners[..., 2] >= NEAR).all(-1),
        normals=normals,
        offsets=(normals * centres).sum(-1),
        zrange=np.stack([np.maximum(face_z.min(-1), NEAR), face_z.max(-1)], -1),
    )


def _face_polygons(
    boxes: _CameraBoxes, m: int, cam: CameraSpec, glass_ok: bool
) -> tuple[list[np.ndarray], list[int], list[bool]]:
    """Visible polygons of box m in pixels (each (L, 2)), body before its window band, with face index and
    is-glass flag. Near-clipped only when some corner of the box is behind the near plane."""
    pixels: list[np.ndarray] = []
    faces: list[int] = []
    glass: list[bool] = []
    for face in np.flatnonzero(boxes.offsets[m] < 0):
        windowed = glass_ok and face < len(SIDE_FACES)
        if boxes.in_front[m]:
            body = boxes.pixels[m, FACE_VERTICES[face]]
            band = boxes.glass_pixels[m, face] if windowed else None
        else:
            clipped = clip_near(boxes.corners[m, FACE_VERTICES[face]])
            body = project(clipped, cam) if len(clipped) >= 3 else None
            band = None
            if body is not None and windowed:
                clipped = clip_near(boxes.glass[m, face])
                band = project(clipped, cam) if len(clipped) >= 3 else None
        for poly, is_glass in ((body, False), (band, True)):
            if poly is not None:
                pixels.append(poly)
                faces.append(int(face))
                glass.append(is_glass)
    return pixels, faces, glass


def _draw_box(view: CameraView, boxes: _CameraBoxes, m: int, prep: Prepared, cam: CameraSpec) -> None:
    """Rasterise box m's visible faces into a label mask over their bounding rectangle, then depth-test per pixel;
    the pixels it wins take its colour, depth and scene row (view.owner).

    Label k + 1 marks polygon k; a face's depth at a pixel centre is d / (n . r) for the ray r = ((u - cx) / f,
    (v - cy) / f, 1), clamped to the face's depth range against rasterisation overshoot at silhouettes.
    """
    pixels, face_list, glass_list = _face_polygons(boxes, m, cam, bool(prep.has_glass[boxes.index[m]]))
    if not pixels:
        return
    allpix = np.concatenate(pixels)
    x0, y0 = np.floor(allpix.min(0)).astype(int)
    x1, y1 = np.ceil(allpix.max(0)).astype(int) + 1
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, cam.width), min(y1, cam.height)
    if x0 >= x1 or y0 >= y1:
        return
    labels = np.zeros((y1 - y0, x1 - x0), dtype=np.uint8)
    for k, pix in enumerate(pixels):
        cv2.fillPoly(labels, [fixed_point(pix, (x0, y0))], k + 1, cv2.LINE_8, FIXED_SHIFT)  # type: ignore[call-overload]
    faces = np.asarray(face_list)
    table = np.zeros((len(faces) + 1, len(_Plane)), dtype=np.float32)  # row 0: no polygon -> z = inf
    table[0, _Plane.NZ], table[0, _Plane.ZLO], table[0, _Plane.ZHI] = -1.0, np.inf, np.inf
    table[1:, _Plane.NX : _Plane.NZ + 1] = boxes.normals[m, faces]
    table[1:, _Plane.D] = boxes.offsets[m, faces]
    table[1:, _Plane.ZLO : _Plane.ZHI + 1] = boxes.zrange[m, faces]
    t = table[labels]  # (h, w, 6)
    f = cam.focal
    ray_x = (np.arange(x0, x1, dtype=np.float32) + (0.5 - cam.width / 2)) / f  # (w,)
    ray_y = (np.arange(y0, y1, dtype=np.float32) + (0.5 - cam.height / 2))[:, None] / f  # (h, 1)
    denom = t[..., _Plane.NX] * ray_x + t[..., _Plane.NY] * ray_y + t[..., _Plane.NZ]
    z = t[..., _Plane.D] / np.minimum(denom, -1e-9)
    np.clip(z, t[..., _Plane.ZLO], t[..., _Plane.ZHI], out=z)
    zrect = view.depth[y0:y1, x0:x1]
    closer = z < zrect
    np.copyto(zrect, z, where=closer)
    b = boxes.index[m]
    np.copyto(view.owner[y0:y1, x0:x1], b, where=closer)
    glass = np.asarray(glass_list)[:, None]
    colors = np.where(glass, prep.glass_colors[b, np.minimum(faces, 3)], prep.face_colors[b, faces])  # (K, 3)
    colors = np.concatenate([np.zeros((1, 3)), colors]).round().astype(np.uint8)
    np.copyto(view.image[y0:y1, x0:x1], colors[labels], where=closer[..., None])


class _Plane(enum.IntEnum):
    """Columns of _draw_box's per-polygon table: plane normal and offset (camera axes), face depth range."""

    NX = 0
    NY = 1
    NZ = 2
    D = 3
    ZLO = 4
    ZHI = 5


def apply_fog(image: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Blend each pixel towards SKY_HORIZON by exp(-depth / FOG_DISTANCE); depth 0 (sky) stays unchanged."""
    keep = cv2.exp(depth * np.float32(-1.0 / FOG_DISTANCE))  # (H, W) float32
    return cv2.blendLinear(image, _fog_image(*depth.shape), keep, 1.0 - keep)


@functools.lru_cache(maxsize=16)
def _fog_image(height: int, width: int) -> np.ndarray:
    """(H, W, 3) uint8 image of the fog colour (read-only, shared)."""
    out = np.empty((height, width, 3), dtype=np.uint8)
    out[:] = SKY_HORIZON.round().astype(np.uint8)
    out.setflags(write=False)
    return out


NO_BOX = -1
"""CameraView.owner of a pixel that no box covers (sky, ground)."""


@dataclasses.dataclass
class CameraView:
    """One camera's render (a drawing target while it is made).

    Attributes:
        image: (H, W, 3) uint8 RGB.
        depth: (H, W) float32 metric z along the camera axis, 0 for sky (while drawing: the z-buffer, inf for sky).
        owner: (H, W) int32 id buffer: the row of RenderScene.boxes drawn at each pixel after the depth test,
            NO_BOX where no box is.
    """

    image: np.ndarray
    depth: np.ndarray
    owner: np.ndarray

    @staticmethod
    def background(cam: CameraSpec) -> CameraView:
        """Sky and ground (sky_and_ground), no box: the view every renderer starts from."""
        image, ground_depth = sky_and_ground(cam.width, cam.height, cam.focal, cam.z)
        return CameraView(image.copy(), ground_depth.copy(), np.full((cam.height, cam.width), NO_BOX, np.int32))

    def finish(self) -> CameraView:
        """Sky depth inf -> 0 and fog applied to the image (apply_fog); returns self."""
        self.depth[np.isinf(self.depth)] = 0.0  # sky
        self.image = apply_fog(self.image, self.depth)
        return self


def _render_camera(prep: Prepared, cam: CameraSpec) -> CameraView:
    """One camera: image, depth (0 for sky) and id buffer."""
    view = CameraView.background(cam)
    _draw_polygons(view.image, prep.sidewalks, SIDEWALK_COLOR, cam)
    _draw_polygons(view.image, prep.road, ROAD_COLOR, cam)
    _draw_polygons(view.image, prep.paint, MARKING_COLOR, cam)
    _draw_polygons(view.image, prep.markings, MARKING_COLOR, cam)
    _draw_quads(view.image, prep.shadow_quads, SHADOW_COLOR, cam)
    boxes = _camera_boxes(prep, cam)
    for m in range(len(boxes.index)):
        _draw_box(view, boxes, m, prep, cam)
    return view.finish()


def check_rig(rig: Sequence[CameraSpec]) -> None:
    if len(rig) == 0:
        raise ValueError("render: rig must hold at least one CameraSpec")
    sizes = {(c.width, c.height) for c in rig}
    if len(sizes) != 1:
        raise ValueError(f"render: every camera of the rig must have the same resolution, got {sorted(sizes)}")


def camera_set(rig: Sequence[CameraSpec], views: Sequence[CameraView], depth: bool) -> CameraSet:
    return CameraSet(
        images=np.stack([v.image for v in views]),  # (V, H, W, 3)
        intrinsics=np.stack([c.intrinsics() for c in rig]),  # (V, 3, 3)
        sensor2ego=np.stack([c.sensor2ego() for c in rig]),  # (V, 4, 4)
        names=tuple(c.name for c in rig),
        depth=np.stack([v.depth for v in views]) if depth else None,  # (V, H, W)
    )


def visible_pixels(views: Sequence[CameraView], num_boxes: int) -> np.ndarray:
    """(V, N) int64: how many pixels of camera v box n owns after the depth test (CameraView.owner)."""
    return np.stack([np.bincount(v.owner[v.owner != NO_BOX], minlength=num_boxes) for v in views]).astype(np.int64)


DrawCamera = Callable[[Prepared, CameraSpec], CameraView]
"""A renderer of one camera (this module's _render_camera, render_reference's naive one)."""


def render_rig(
    scene: RenderScene, rig: Sequence[CameraSpec], depth: bool, draw: DrawCamera
) -> tuple[CameraSet, np.ndarray]:
    """Validate, prepare and draw every camera of `rig` with `draw`: (CameraSet, visible pixels (V, N))."""
    scene.validate()
    check_rig(rig)
    prep = prepare(scene)
    views = [draw(prep, cam) for cam in rig]
    return camera_set(rig, views, depth), visible_pixels(views, len(prep.corners))


def render_visibility(
    scene: RenderScene, rig: Sequence[CameraSpec], depth: bool = False
) -> tuple[CameraSet, np.ndarray]:
    """`render`, and how much of each box can be seen: (CameraSet, counts).

    counts: (V, N) int64, the pixels of camera v (rig order) on which box n (RenderScene.boxes row) is the nearest
    surface after the depth test; 0 for a box hidden behind nearer ones, outside the view or behind the camera.
    The images and depth are those of `render` (one code path).
    """
    return render_rig(scene, rig, depth, _render_camera)


def render(scene: RenderScene, rig: Sequence[CameraSpec], depth: bool = False) -> CameraSet:
    """Render every camera of `rig`; intrinsics and sensor2ego of the rig go into the CameraSet.

    All cameras must share one resolution. With depth=True, CameraSet.depth holds metric z along each camera axis
    (0 for sky). render_visibility also counts each box's visible pixels.
    """
    return render_visibility(scene, rig, depth)[0]
