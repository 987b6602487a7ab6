"""Tests of the multi-camera renderer (gamead/world/render.py).

The strongest check is an independent ray caster written here: for every pixel centre it intersects the camera ray
with the ground plane and with a box (slab test, in the box's own frame) and compares the depth with the renderer's.
Visible-pixel counts (the id buffer) are checked on hand-made occlusions and against the naive reference renderer.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from gamead import geometry
from gamead.testing.render_example import example_scene
from gamead.types import CAMERA_NAMES, EGO_LENGTH, EGO_WIDTH, BoxIndex
from gamead.world import cameras
from gamead.world import render as R
from gamead.world.bev import BEV_EGO_COLOR, render_bev
from gamead.world.render_geometry import MARKING_WIDTH, marking_polygons
from gamead.world.render_reference import render_reference, render_reference_visibility

W, H = 352, 128


def _scene(boxes=(), roads=(), markings=(), dashed=None, ids=None) -> R.RenderScene:
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    return R.RenderScene(
        road_polygons=[np.asarray(p, dtype=np.float64) for p in roads],
        markings=[np.asarray(m, dtype=np.float64) for m in markings],
        marking_dashed=list(dashed) if dashed is not None else [False] * len(markings),
        boxes=boxes,
        box_ids=None if ids is None else np.asarray(ids),
    )


def _box(x, y, z=None, length=1.0, width=1.0, height=1.0, yaw=0.0) -> list[float]:
    return [x, y, height / 2 if z is None else z, length, width, height, yaw]


def _camera(name: str, width: int = W, height: int = H) -> cameras.CameraSpec:
    return next(c for c in cameras.nuscenes_rig(width, height) if c.name == name)


def _ray_cast_depth(cam: cameras.CameraSpec, box: np.ndarray | None) -> np.ndarray:
    """(H, W) depth along the camera axis of the first hit (ground plane z = 0 or the box), 0 for sky."""
    u = np.arange(cam.width) + 0.5
    v = np.arange(cam.height) + 0.5
    uu, vv = np.meshgrid(u, v)
    k = cam.intrinsics()
    rays_cam = np.stack([(uu - k[0, 2]) / k[0, 0], (vv - k[1, 2]) / k[1, 1], np.ones_like(uu)], -1)  # (H, W, 3)
    rays = rays_cam @ cam.rotation().T  # (H, W, 3) ego directions with unit camera-z component
    origin = np.array([cam.x, cam.y, cam.z])
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(rays[..., 2] < 0, -origin[2] / rays[..., 2], np.inf)
    t_box = np.full(uu.shape, np.inf)
    if box is not None:
        c, s = math.cos(box[BoxIndex.YAW]), math.sin(box[BoxIndex.YAW])
        to_box = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
        o = to_box @ (origin - box[:3])
        d = rays @ to_box.T
        half = box[3:6] / 2
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-half - o) / d, (half - o) / d
        t_near = np.nanmax(np.minimum(t1, t2), -1)
        t_far = np.nanmin(np.maximum(t1, t2), -1)
        hit = (t_near <= t_far) & (t_near > 0)
        t_box = np.where(hit, t_near, np.inf)
    t = np.minimum(t_ground, t_box)
    return np.where(np.isfinite(t), t, 0.0)


# --- cameras and rig ----------------------------------------------------------------------------------------------


def test_rig_matches_reference_section_4_in_canonical_frame():
    rig = cameras.nuscenes_rig()
    assert tuple(c.name for c in rig) == CAMERA_NAMES
    expected = {
        "CAM_FRONT": (0.80, 0.0, 0.0, 70.0),
        "CAM_FRONT_LEFT": (0.27, 0.55, 55.0, 70.0),
        "CAM_FRONT_RIGHT": (0.27, -0.55, -55.0, 70.0),
        "CAM_BACK": (-2.0, 0.0, 180.0, 110.0),
        "CAM_BACK_LEFT": (-0.32, 0.55, 110.0, 70.0),
        "CAM_BACK_RIGHT": (-0.32, -0.55, -110.0, 70.0),
    }
    for cam in rig:
        x, y, yaw, fov = expected[cam.name]
        assert (cam.x, cam.y, cam.z, cam.fov) == pytest.approx((x, y, 1.6, fov))
        assert math.cos(cam.yaw) == pytest.approx(math.cos(math.radians(yaw)))
        assert math.sin(cam.yaw) == pytest.approx(math.sin(math.radians(yaw)), abs=1e-12)


@pytest.mark.parametrize("name", CAMERA_NAMES)
def test_sensor2ego_axes(name):
    cam = _camera(name)
    t = cam.sensor2ego()
    rot = t[:3, :3]
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(rot) == pytest.approx(1.0)
    np.testing.assert_allclose(rot[:, 2], [math.cos(cam.yaw), math.sin(cam.yaw), 0.0], atol=1e-12)  # forward
    np.testing.assert_allclose(rot[:, 1], [0.0, 0.0, -1.0], atol=1e-12)  # image down = ego down
    # image right = forward turned clockwise (y is left in the ego frame)
    np.testing.assert_allclose(rot[:, 0], [math.sin(cam.yaw), -math.cos(cam.yaw), 0.0], atol=1e-12)
    np.testing.assert_allclose(t[:3, 3], [cam.x, cam.y, cam.z])


@pytest.mark.parametrize(("width", "height"), [(352, 128), (704, 256), (100, 300), (1, 1)])
def test_intrinsics(width, height):
    for cam in cameras.nuscenes_rig(width, height):
        k = cam.intrinsics()
        f = width / 2 / math.tan(math.radians(cam.fov) / 2)
        np.testing.assert_allclose(k, [[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]])


def test_camera_spec_rejects_bad_values():
    with pytest.raises(ValueError, match="fov"):
        cameras.CameraSpec("c", 0, 0, 1.6, 0, 180.0)
    with pytest.raises(ValueError, match="width and height"):
        cameras.CameraSpec("c", 0, 0, 1.6, 0, 70.0, 0, 10)
    with pytest.raises(ValueError, match="z"):
        cameras.CameraSpec("c", 0, 0, 0.0, 0, 70.0)


# --- projection of known points -----------------------------------------------------------------------------------


@pytest.mark.parametrize("name", CAMERA_NAMES)
def test_point_on_optical_axis_lands_on_principal_point(name):
    cam = _camera(name)
    point = np.array([cam.x, cam.y, cam.z]) + 10.0 * np.array([math.cos(cam.yaw), math.sin(cam.yaw), 0.0])
    cams = R.render(_scene([_box(*point, length=0.4, width=0.4, height=0.4, yaw=cam.yaw)]), [cam], depth=True)
    uvw = cams.lidar2img()[0] @ np.append(point, 1.0)
    np.testing.assert_allclose(uvw[:2] / uvw[2], [W / 2, H / 2], atol=1e-9)
    # the small cube is drawn around the principal point, its front face 0.2 m nearer than its centre
    for row, col in [(H // 2, W // 2), (H // 2 - 1, W // 2 - 1)]:
        assert cams.depth[0, row, col] == pytest.approx(9.8, abs=1e-4)


@pytest.mark.parametrize(
    ("bearing", "expected"),
    [(0.0, "CAM_FRONT"), (60.0, "CAM_FRONT_LEFT"), (-60.0, "CAM_FRONT_RIGHT"), (180.0, "CAM_BACK")]
    + [(110.0, "CAM_BACK_LEFT"), (-110.0, "CAM_BACK_RIGHT")],
)
def test_box_appears_in_the_camera_facing_it(bearing, expected):
    rig = cameras.nuscenes_rig()
    a = math.radians(bearing)
    empty = R.render(_scene(), rig, depth=True)
    cams = R.render(_scene([_box(12 * math.cos(a), 12 * math.sin(a), height=1.5)]), rig, depth=True)
    changed = [int((cams.depth[v] != empty.depth[v]).sum()) for v in range(len(rig))]
    assert [n > 0 for n in changed] == [name == expected for name in CAMERA_NAMES], changed


@settings(max_examples=25, deadline=None)
@given(
    x=st.floats(-30, 30),
    y=st.floats(-30, 30),
    z=st.floats(0.3, 4.0),
)
def test_lidar2img_points_to_the_pixel_the_renderer_drew(x, y, z):
    """A small cube at an ego point is drawn at floor(lidar2img(point)) in every camera that sees the point."""
    point = np.array([x, y, z])
    rig = cameras.nuscenes_rig()
    cams = R.render(_scene([_box(x, y, z, 0.3, 0.3, 0.3, yaw=0.7)]), rig, depth=True)
    uvw = cams.lidar2img() @ np.append(point, 1.0)  # (V, 4)
    for v, cam in enumerate(rig):
        depth = uvw[v, 2]
        if depth < 1.0:
            continue
        u, row = uvw[v, 0] / depth, uvw[v, 1] / depth
        if not (1 <= u < W - 1 and 1 <= row < H - 1):
            continue
        drawn = cams.depth[v, int(row), int(u)]
        assert abs(drawn - depth) < 0.3, (cam.name, drawn, depth)


# --- occlusion, depth, near plane ---------------------------------------------------------------------------------


def test_near_box_occludes_far_box_regardless_of_order():
    near = _box(10.8, 0.0, length=2.0, width=2.0, height=2.0)
    far = _box(20.8, 0.0, length=2.0, width=6.0, height=5.0)
    cam = _camera("CAM_FRONT")
    a = R.render(_scene([near, far], ids=[1, 2]), [cam], depth=True)
    b = R.render(_scene([far, near], ids=[2, 1]), [cam], depth=True)
    np.testing.assert_array_equal(a.images, b.images)
    assert a.depth[0, H // 2, W // 2] == pytest.approx(9.0, abs=1e-4)  # near box front face
    front_color = a.images[0, H // 2, W // 2]
    alone = R.render(_scene([near], ids=[1]), [cam])
    np.testing.assert_array_equal(front_color, alone.images[0, H // 2, W // 2])
    # the far box still shows beside the near one
    assert np.isclose(a.depth[0], 19.0, atol=1e-3).sum() > 100


def test_depth_of_a_frontal_wall_is_its_distance():
    cam = _camera("CAM_FRONT")
    wall = _box(20.8 + 0.5, 0.0, length=1.0, width=60.0, height=30.0)  # front face at x = 20.8: 20 m from camera
    cams = R.render(_scene([wall]), [cam], depth=True)
    k = cam.intrinsics()
    rows = np.arange(H) + 0.5 - k[1, 2]
    ground = np.where(rows > 0, k[1, 1] * 1.6 / np.where(rows > 0, rows, 1), np.inf)
    on_wall = ground > 20.0  # every pixel whose ground point lies beyond the wall sees the wall instead
    np.testing.assert_allclose(cams.depth[0][np.broadcast_to(on_wall[:, None], (H, W))], 20.0, atol=1e-3)
    assert cams.depth[0, 0].min() == pytest.approx(20.0, abs=1e-3)  # the wall covers the sky too


def _coverage_centroid(depth: np.ndarray, ground: np.ndarray) -> np.ndarray:
    rows, cols = np.nonzero(~np.isclose(depth, ground, rtol=1e-5))
    return np.array([rows.mean(), cols.mean()])


@pytest.mark.parametrize("name", ["CAM_FRONT", "CAM_FRONT_LEFT", "CAM_BACK"])
def test_depth_matches_independent_ray_caster(name):
    """Depth agrees with ray casting except on silhouette pixels."""
    cam = _camera(name)
    rng = np.random.default_rng(3)
    for _ in range(4):
        a = rng.uniform(-math.pi, math.pi)
        centre = np.array([cam.x, cam.y]) + rng.uniform(3, 15) * np.array(
            [math.cos(cam.yaw + 0.3 * a), math.sin(cam.yaw + 0.3 * a)]
        )
        size = rng.uniform([1, 1, 1], [8, 3, 4])
        box = np.array(_box(*centre, length=size[0], width=size[1], height=size[2], yaw=a))
        got = R.render(_scene([box]), [cam], depth=True).depth[0]
        want = _ray_cast_depth(cam, box)
        close = np.isclose(got, want, rtol=1e-4, atol=1e-4)
        assert close.mean() > 0.99, close.mean()  # only silhouette pixels may differ


def test_silhouettes_are_not_shifted():
    """cv2 rounds polygon vertices to whole pixels, so one box's outline may be off by up to a pixel; over many
    boxes the centroid of the drawn pixels must match the ray caster's on average (no half-pixel convention slip)."""
    cam = _camera("CAM_FRONT")
    ground = _ray_cast_depth(cam, None)
    rng = np.random.default_rng(5)
    shifts = []
    for _ in range(30):
        size = rng.uniform([0.5, 0.5, 0.5], [3, 3, 2])
        box = np.array(_box(rng.uniform(6, 20), rng.uniform(-3, 3), rng.uniform(1.0, 2.5), *size, rng.uniform(-3, 3)))
        got = R.render(_scene([box]), [cam], depth=True).depth[0]
        want = _ray_cast_depth(cam, box)
        shifts.append(_coverage_centroid(got, ground) - _coverage_centroid(want, ground))
    shifts = np.array(shifts)
    assert np.abs(shifts).max() < 1.0
    assert np.abs(shifts.mean(0)).max() < 0.15, shifts.mean(0)


@pytest.mark.parametrize(
    ("name", "box"),
    [
        # a truck alongside the ego, from behind the side camera to far ahead
        ("CAM_FRONT_LEFT", _box(3.0, 2.6, length=16.0, width=2.5, height=3.5)),
        # a thin wall from behind-right of the camera to ahead-left: its edges cross the camera plane, so points
        # behind the camera must be clipped, not projected (they would land on the wrong side)
        ("CAM_FRONT", _box(0.9, 1.0, length=10.58, width=0.3, height=3.0, yaw=math.atan2(4.0, 9.8))),
    ],
)
def test_box_straddling_the_camera_plane(name, box):
    """Clipped at the near plane, the depth of a box that reaches behind the camera agrees with the ray caster."""
    cam = _camera(name)
    got = R.render(_scene([box]), [cam], depth=True).depth[0]
    want = _ray_cast_depth(cam, np.array(box))
    assert np.isclose(got, want, rtol=1e-4, atol=1e-4).mean() > 0.99
    assert (got[got > 0] >= cameras.NEAR).all()


def test_box_behind_camera_draws_nothing_and_camera_inside_box_is_safe():
    cam = _camera("CAM_FRONT")
    empty = R.render(_scene(), [cam], depth=True)
    behind = R.render(_scene([_box(-10.0, 0.0, height=3.0)]), [cam], depth=True)
    np.testing.assert_array_equal(behind.images, empty.images)
    inside = R.render(_scene([_box(0.8, 0.0, z=1.6, length=2, width=2, height=2)]), [cam], depth=True)
    assert np.isfinite(inside.depth).all()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_example_scene_is_a_typical_scene_without_overlaps(seed):
    scene = example_scene(seed)
    scene.validate()
    assert len(scene.boxes) == 30 and len(scene.road_polygons) >= 20 and len(scene.markings) >= 40
    bev = torch.as_tensor(scene.boxes[:, [BoxIndex.X, BoxIndex.Y, BoxIndex.LENGTH, BoxIndex.WIDTH, BoxIndex.YAW]])
    hits = geometry.boxes_intersect(bev[:, None], bev[None])  # (N, N)
    assert hits.sum() == len(bev)  # each box meets only itself
    ego = torch.tensor([0.0, 0.0, EGO_LENGTH, EGO_WIDTH, 0.0], dtype=bev.dtype)
    assert not geometry.boxes_intersect(bev, ego).any()
    np.testing.assert_allclose(scene.boxes[:, BoxIndex.Z], scene.boxes[:, BoxIndex.HEIGHT] / 2)  # on the ground


def test_matches_naive_reference_on_example_scene():
    scene = example_scene(seed=1)
    rig = cameras.nuscenes_rig()
    fast = R.render(scene, rig, depth=True)
    slow = render_reference(scene, rig, depth=True)
    assert (fast.images == slow.images).all(-1).mean() > 0.99
    assert np.isclose(fast.depth, slow.depth, rtol=1e-4).mean() > 0.99


# --- visibility: the id buffer and per-box pixel counts ---------------------------------------------------------


def test_lone_box_owns_exactly_the_pixels_it_draws():
    """A box 12 m ahead: CAM_FRONT counts the pixels whose depth it changed (and the id buffer says are its own);
    the other cameras count none."""
    rig = cameras.nuscenes_rig(96, 32)
    scene = _scene([_box(12.0, 0.0, length=2.0, width=2.0, height=1.5)])
    cams, counts = R.render_visibility(scene, rig, depth=True)
    assert counts.shape == (6, 1) and counts.dtype == np.int64
    changed = (cams.depth != R.render(_scene(), rig, depth=True).depth).sum((1, 2))  # (V,)
    front = CAMERA_NAMES.index("CAM_FRONT")
    assert counts[front, 0] > 20
    np.testing.assert_array_equal(counts[:, 0], changed)
    owner = R._render_camera(R.prepare(scene), rig[front]).owner  # (H, W)
    assert counts[front, 0] == (owner == 0).sum() and set(np.unique(owner)) == {R.NO_BOX, 0}


def test_box_hidden_behind_a_nearer_box_has_no_visible_pixel():
    """Behind a 2 m cube 9 m ahead of CAM_FRONT, a 1 m cube at 20 m is wholly hidden; alone it is seen."""
    cam = _camera("CAM_FRONT", 96, 32)
    near, far = _box(10.8, 0.0, length=2.0, width=2.0, height=2.0), _box(20.8, 0.0)
    _, alone = R.render_visibility(_scene([far]), [cam])
    _, near_alone = R.render_visibility(_scene([near]), [cam])
    _, both = R.render_visibility(_scene([near, far]), [cam])
    _, swapped = R.render_visibility(_scene([far, near]), [cam])
    assert alone[0, 0] > 0
    np.testing.assert_array_equal(both[0], [near_alone[0, 0], 0])
    np.testing.assert_array_equal(swapped[0], both[0, ::-1])  # counts follow the scene's rows


def test_box_behind_the_camera_has_no_visible_pixel():
    rig = cameras.nuscenes_rig(96, 32)
    _, counts = R.render_visibility(_scene([_box(-10.0, 0.0, height=3.0)]), rig)
    seen = {name: int(n) for name, n in zip(CAMERA_NAMES, counts[:, 0], strict=True)}
    assert seen["CAM_FRONT"] == seen["CAM_FRONT_LEFT"] == seen["CAM_FRONT_RIGHT"] == 0
    assert seen["CAM_BACK"] > 0  # the rear camera does see it


def test_visibility_of_no_box():
    cams, counts = R.render_visibility(_scene(), cameras.nuscenes_rig(32, 16), depth=True)
    assert counts.shape == (6, 0) and cams.depth is not None


def _random_scene(seed: int, n: int = 12) -> R.RenderScene:
    """n boxes of random size and yaw within 30 m, apart from each other and from the ego's cameras."""
    rng = np.random.default_rng(seed)
    boxes: list[list[float]] = []
    while len(boxes) < n:
        size = rng.uniform([0.5, 0.5, 0.8], [10.0, 3.0, 3.5])
        xy = rng.uniform(-30.0, 30.0, 2)
        radius = math.hypot(size[0], size[1]) / 2
        apart = all(math.dist(xy, b[:2]) > radius + math.hypot(b[3], b[4]) / 2 for b in boxes)
        if apart and math.hypot(*xy) > radius + 3.0:
            boxes.append(_box(*xy, length=size[0], width=size[1], height=size[2], yaw=rng.uniform(-math.pi, math.pi)))
    return _scene(boxes)


@pytest.mark.parametrize("seed", range(8))
def test_visible_pixels_match_naive_reference_on_random_scenes(seed):
    """Both renderers count each box's pixels alike; only silhouette pixels may differ (the reference also draws
    back faces, which can add an edge pixel)."""
    scene, rig = _random_scene(seed), cameras.nuscenes_rig(96, 32)
    _, fast = R.render_visibility(scene, rig)
    _, slow = render_reference_visibility(scene, rig)
    assert fast.shape == slow.shape == (6, 12) and slow.sum() > 500
    assert (np.abs(fast - slow) <= 8 + 0.05 * slow).all(), (fast, slow)
    assert np.abs(fast - slow).sum() <= 0.005 * slow.sum()
    assert ((fast > 0) == (slow > 0))[slow >= 10].all()


# --- empty and degenerate scenes ----------------------------------------------------------------------------------


@pytest.mark.parametrize(("width", "height"), [(352, 128), (64, 48)])
def test_empty_scene_is_sky_above_horizon_and_ground_below(width, height):
    rig = cameras.nuscenes_rig(width, height)
    cams = R.render(_scene(), rig, depth=True)
    cams.validate()
    assert cams.images.shape == (6, height, width, 3) and cams.images.dtype == np.uint8
    assert cams.depth.shape == (6, height, width) and cams.depth.dtype == np.float32
    sky, ground = cams.images[:, : height // 2].astype(int), cams.images[:, height // 2 :].astype(int)
    assert (sky[..., 2] > sky[..., 0]).all()  # blue sky
    assert (cams.depth[:, : height // 2] == 0).all()
    for v, cam in enumerate(rig):
        rows = np.arange(height // 2, height) + 0.5 - height / 2
        depth = cam.focal * 1.6 / rows
        np.testing.assert_allclose(cams.depth[v, height // 2 :, 0], depth, rtol=1e-5)
        keep = np.exp(-depth / R.FOG_DISTANCE)[:, None]  # ground colour fading into the horizon colour
        want = R.SKY_HORIZON + (np.asarray(R.GROUND_COLOR) - R.SKY_HORIZON) * keep
        assert np.abs(ground[v, :, 0] - want).max() <= 1.0
        near = depth < 100
        assert (ground[v, near, :, 1] > ground[v, near, :, 2]).all()  # green-brown where not hazy
    assert (cams.images[:, 0] == cams.images[:, 0, :1]).all()  # sky rows are uniform across the image


def test_degenerate_inputs_render():
    rig = cameras.nuscenes_rig(32, 16)
    zero = _box(5.0, 0.0, length=0.0, width=0.0, height=0.0)
    cams = R.render(_scene([zero], roads=[[[1, 0], [1, 0], [1, 0]]], markings=[[[2, 0], [2, 0]]]), rig, depth=True)
    assert np.isfinite(cams.depth).all()
    cams.validate()
    bev = render_bev(_scene(), size=8)
    assert bev.shape == (8, 8, 3)
    assert R.render(_scene(), rig).depth is None


def test_scene_validation_names_the_field():
    with pytest.raises(ValueError, match="boxes"):
        R.render(R.RenderScene([], [], [], np.zeros((2, 5))), cameras.nuscenes_rig())
    with pytest.raises(ValueError, match="marking_dashed"):
        R.render(R.RenderScene([], [np.zeros((2, 2))], [], np.zeros((0, 7))), cameras.nuscenes_rig())
    with pytest.raises(ValueError, match=r"road_polygons\[0\]"):
        R.render(R.RenderScene([np.zeros((2, 2))], [], [], np.zeros((0, 7))), cameras.nuscenes_rig())
    with pytest.raises(ValueError, match="NaN"):
        R.render(_scene([[np.nan, 0, 0, 1, 1, 1, 0]]), cameras.nuscenes_rig())
    with pytest.raises(ValueError, match="box_colors"):
        R.render(R.RenderScene([], [], [], np.zeros((1, 7)), box_colors=np.zeros((2, 3))), cameras.nuscenes_rig())
    with pytest.raises(ValueError, match="same resolution"):
        R.render(_scene(), [_camera("CAM_FRONT"), _camera("CAM_BACK", 64, 32)])
    with pytest.raises(ValueError, match="at least one"):
        R.render(_scene(), [])


# --- ground layers ------------------------------------------------------------------------------------------------


def _strip_spans(scene: R.RenderScene) -> np.ndarray:
    """(G, 2) sorted x extents of the painted strips of a scene whose markings run along x."""
    parts = marking_polygons(scene).parts()
    return np.array(sorted((p[:, 0].min(), p[:, 0].max()) for p in parts)).reshape(-1, 2)


def test_dash_pattern_and_offset():
    line = [[0.0, 0.0], [15.0, 0.0], [30.0, 0.0]]  # two segments: a strip may span a vertex
    half = MARKING_WIDTH / 2
    # dashes [0, 3], [9, 12], [18, 21], [27, 30], each lengthened by half a width at both ends
    want = [[0, 3], [9, 12], [18, 21], [27, 30]]
    np.testing.assert_allclose(_strip_spans(_scene(markings=[line], dashed=[True])), np.add(want, [-half, half]))
    shifted = _scene(markings=[line], dashed=[True])
    shifted.marking_offset = [1.0]  # the line starts 1 m into the pattern: the first dash is 2 m long
    np.testing.assert_allclose(
        _strip_spans(shifted), np.add([[0, 2], [8, 11], [17, 20], [26, 29]], [-half, half]), atol=1e-9
    )
    solid = marking_polygons(_scene(markings=[line, [[0.0, 5.0], [10.0, 5.0]]], dashed=[False, False]))
    assert len(solid.starts) == 2  # one strip per solid line
    np.testing.assert_allclose(_strip_spans(_scene(markings=[line], dashed=[False])), [[-half, 30 + half]])


def test_marking_strip_is_mitred_at_bends():
    """A solid line bending by 90 degrees: a closed strip whose area is length x width (mitred corner)."""
    strip = marking_polygons(_scene(markings=[[[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]])).parts()
    assert len(strip) == 1
    xy = strip[0][:, :2]
    area = 0.5 * abs(np.dot(xy[:, 0], np.roll(xy[:, 1], -1)) - np.dot(xy[:, 1], np.roll(xy[:, 0], -1)))
    assert area == pytest.approx((20.0 + MARKING_WIDTH) * MARKING_WIDTH, rel=1e-6)


def _ground_points(cam: cameras.CameraSpec) -> np.ndarray:
    """(H, W, 2) ego x, y where each pixel-centre ray meets the ground; NaN for sky."""
    uu, vv = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    k = cam.intrinsics()
    rays = np.stack([(uu - k[0, 2]) / k[0, 0], (vv - k[1, 2]) / k[1, 1], np.ones_like(uu)], -1) @ cam.rotation().T
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(rays[..., 2] < 0, -cam.z / rays[..., 2], np.nan)
    return np.array([cam.x, cam.y]) + t[..., None] * rays[..., :2]


def _within_a_pixel(drawn: np.ndarray, want: np.ndarray, region: np.ndarray) -> float:
    """Share of `region` pixels where `drawn` agrees with `want` up to a one-pixel outline (rasterisation rounds
    vertices to whole pixels and anti-aliases edges)."""
    kernel = np.ones((3, 3), np.uint8)
    inner = cv2.erode(want.astype(np.uint8), kernel).astype(bool)
    outer = cv2.dilate(want.astype(np.uint8), kernel).astype(bool)
    ok = (drawn | ~inner) & (~drawn | outer)
    return float(ok[region].mean())


@pytest.mark.parametrize("name", ["CAM_FRONT", "CAM_FRONT_LEFT", "CAM_BACK_RIGHT"])
def test_road_polygon_reaching_behind_the_camera(name):
    """A 12 m wide road from 50 m behind to 60 m ahead (so it is clipped at the near plane) covers exactly the
    pixels whose ground point lies on it."""
    cam = _camera(name)
    road = [[-50.0, -6.0], [60.0, -6.0], [60.0, 6.0], [-50.0, 6.0]]
    with_road = R.render(_scene(roads=[road]), [cam]).images[0].astype(int)
    drawn = np.abs(with_road - R.render(_scene(), [cam]).images[0]).max(-1) > 8  # anti-aliased: >= ~30 % covered
    xy = _ground_points(cam)
    with np.errstate(invalid="ignore"):
        want = (np.abs(xy[..., 1]) < 6.0) & (xy[..., 0] > -50.0) & (xy[..., 0] < 60.0)
    near = np.hypot(*(xy - [cam.x, cam.y]).transpose(2, 0, 1)) < 80.0  # haze hides the far road colour
    assert want[near].sum() > 200
    assert _within_a_pixel(drawn, want, near) > 0.999
    # a painted line along the road's middle, also from behind the camera: paint only where the line is
    line = R.render(_scene(roads=[road], markings=[[[-50.0, 2.0], [60.0, 2.0]]]), [cam]).images[0].astype(int)
    painted = np.abs(line - with_road).max(-1) > 8
    with np.errstate(invalid="ignore"):
        on_line = (np.abs(xy[..., 1] - 2.0) < MARKING_WIDTH / 2) & (xy[..., 0] > -50.0) & (xy[..., 0] < 60.0)
    assert _within_a_pixel(painted, on_line, near) > 0.999
    assert painted[near].sum() >= 0.5 * on_line[near].sum()


def test_road_and_marking_are_painted_where_expected():
    cam = _camera("CAM_FRONT")
    road = [[5.0, -3.0], [60.0, -3.0], [60.0, 3.0], [5.0, 3.0]]
    scene = _scene(roads=[road], markings=[[[5.0, 0.0], [60.0, 0.0]]])
    img = R.render(scene, [cam]).images[0].astype(int)
    row = H // 2 + 20  # ground at about 12.5 m
    assert np.abs(img[row, W // 2] - R.MARKING_COLOR).max() < 40  # the line straight ahead
    road_px = img[row, W // 2 + 20]
    assert np.abs(road_px - R.ROAD_COLOR).max() < 25
    assert np.abs(img[row, 5] - R.GROUND_COLOR).max() < 25  # far left of the image: off the road


# --- colours and BEV ----------------------------------------------------------------------------------------------


def test_vehicle_colors_are_stable_and_varied():
    ids = np.arange(200)
    a, b = R.vehicle_colors(ids), R.vehicle_colors(ids)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (200, 3) and a.dtype == np.uint8
    assert len({tuple(c) for c in a}) > 150
    assert a.std(0).min() > 30  # not all one colour
    scene = _scene([_box(10.8, 0, height=1.5), _box(10.8, 0, height=1.5)])
    scene.box_ids = np.array([7, 7])
    per_box = R.prepare(scene).face_colors
    np.testing.assert_array_equal(per_box[0], per_box[1])


def test_faces_lit_differently():
    colors = R.prepare(_scene([_box(10, 0, yaw=0.3)], ids=[4])).face_colors[0]
    assert len({tuple(np.round(c, 3)) for c in colors}) >= 4


def test_render_bev_places_boxes_with_x_up_y_left():
    scene = _scene([_box(10.0, 5.0, length=4.0, width=2.0)])
    scene.box_colors = np.array([[10, 200, 250]], dtype=np.uint8)
    bev = render_bev(scene, extent=40.0, size=400)
    assert bev.shape == (400, 400, 3)
    np.testing.assert_array_equal(bev[155, 175], [10, 200, 250])  # row (40 - x) * 5, column (40 - y) * 5
    np.testing.assert_array_equal(bev[205, 200], BEV_EGO_COLOR)  # ego, just behind its centre
    np.testing.assert_array_equal(bev[250, 175], R.GROUND_COLOR)  # mirrored in x: nothing there
