"""Bench2Drive's rig: sensors() is the issue's rig, and the calibration computed from it projects every camera's
optical axis onto its image centre and points behind a camera nowhere (Bench2Drive issue 36: CAM_BACK)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gamead.bench2drive import rig
from gamead.bench2drive.agent import GameADAgent
from gamead.types import CAMERA_NAMES
from gamead.world.cameras import nuscenes_rig

# The rig, CARLA frame: (x, y, yaw, fov) at z 1.60, 1600 x 900.
EXPECTED = {
    "CAM_FRONT": (0.80, 0.0, 0.0, 70.0),
    "CAM_FRONT_LEFT": (0.27, -0.55, -55.0, 70.0),
    "CAM_FRONT_RIGHT": (0.27, 0.55, 55.0, 70.0),
    "CAM_BACK": (-2.0, 0.0, 180.0, 110.0),
    "CAM_BACK_LEFT": (-0.32, -0.55, -110.0, 70.0),
    "CAM_BACK_RIGHT": (-0.32, 0.55, 110.0, 70.0),
}


def test_sensors_are_bench2drives_rig() -> None:
    specs = GameADAgent().sensors()
    cams = {s["id"]: s for s in specs if s["type"] == "sensor.camera.rgb"}
    assert set(cams) == set(EXPECTED)
    for name, (x, y, yaw, fov) in EXPECTED.items():
        s = cams[name]
        assert (s["x"], s["y"], s["z"], s["yaw"], s["fov"]) == pytest.approx((x, y, 1.60, yaw, fov)), name
        assert (s["width"], s["height"], s["roll"], s["pitch"]) == (1600, 900, 0.0, 0.0)
    others = {s["type"]: s for s in specs if s["type"] != "sensor.camera.rgb"}
    assert set(others) == {"sensor.other.imu", "sensor.other.gnss", "sensor.speedometer"}
    for kind in ("sensor.other.imu", "sensor.other.gnss"):
        assert (others[kind]["x"], others[kind]["y"], others[kind]["z"]) == (-1.4, 0.0, 0.0)
        assert others[kind]["sensor_tick"] == pytest.approx(0.05)
    assert others["sensor.speedometer"]["reading_frequency"] == 20
    assert len({s["id"] for s in specs}) == len(specs)  # the leaderboard refuses duplicated ids


@pytest.mark.parametrize("size", [(1600, 900), (352, 198)])
def test_optical_axis_projects_to_the_image_centre_and_behind_nowhere(size) -> None:
    width, height = size
    k, cam2ego = rig.calibration(width, height)
    for v, name in enumerate(CAMERA_NAMES):
        ego2img = rig.lidar2img(k[v], cam2ego[v])
        centre, forward = cam2ego[v, :3, 3], cam2ego[v, :3, 2]
        for depth in (2.0, 10.0, 50.0):
            pixels, visible = rig.project(centre + depth * forward, ego2img, width, height)
            assert visible, name
            np.testing.assert_allclose(pixels, (width / 2, height / 2), atol=1e-6, err_msg=name)
            _, behind = rig.project(centre - depth * forward, ego2img, width, height)
            assert not behind, name


def test_calibration_looks_where_carla_points_the_camera() -> None:
    _, cam2ego = rig.calibration(1600, 900)
    for v, name in enumerate(CAMERA_NAMES):
        x, y_right, yaw_cw, _ = EXPECTED[name]
        forward = cam2ego[v, :3, 2]  # canonical: y left, yaw counter-clockwise
        yaw = -math.radians(yaw_cw)
        np.testing.assert_allclose(forward, (math.cos(yaw), math.sin(yaw), 0.0), atol=1e-12, err_msg=name)
        np.testing.assert_allclose(cam2ego[v, :3, 3], (x, -y_right, 1.6), atol=1e-12)
        np.testing.assert_allclose(cam2ego[v, :3, 1], (0.0, 0.0, -1.0), atol=1e-12)  # image y points down


def test_calibration_matches_the_world_rig_and_the_agents_crop() -> None:
    k, cam2ego = rig.calibration(352, 198)
    world = nuscenes_rig(352, 128)
    np.testing.assert_allclose(cam2ego, np.stack([c.sensor2ego() for c in world]), atol=1e-12)
    images = {n: np.zeros((900, 1600, 4), dtype=np.uint8) for n in CAMERA_NAMES}
    cams = rig.fit_images(images, 352, 128)
    assert cams.images.shape == (6, 128, 352, 3)
    np.testing.assert_allclose(cams.intrinsics, np.stack([c.intrinsics() for c in world]), rtol=1e-9)
    back = CAMERA_NAMES.index("CAM_BACK")  # issue 36: its lidar2img must carry the intrinsics
    pixels, visible = rig.project(np.array([-12.0, 0.0, 1.6]), cams.lidar2img()[back], 352, 128)
    assert visible
    np.testing.assert_allclose(pixels, (176.0, 64.0), atol=1e-6)
    assert not np.allclose(k[back], np.eye(3))


def test_carla_rotation_matches_carla_when_installed() -> None:
    carla = pytest.importorskip("carla")
    for roll, pitch, yaw in [(0.0, 0.0, 55.0), (10.0, -20.0, 110.0), (-5.0, 30.0, 180.0)]:
        t = carla.Transform(carla.Location(x=1.0, y=2.0, z=3.0), carla.Rotation(pitch=pitch, yaw=yaw, roll=roll))
        np.testing.assert_allclose(np.array(t.get_matrix())[:3, :3], rig.carla_rotation(roll, pitch, yaw), atol=1e-6)
