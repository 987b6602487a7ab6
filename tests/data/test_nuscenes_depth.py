"""LiDAR depth targets of the nuScenes converter: the keyframe's LIDAR_TOP points projected into each stored camera
image (nearest point per pixel), checked by hand, against nuscenes-devkit's map_pointcloud_to_image, against the
agents' boxes, and through the store with the ConvertConfig.lidar_depth switch."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gamead.data import nuscenes as nu
from gamead.data import nuscenes_sensors as sensors
from gamead.data.store import read_dataset_meta, read_scene, write_dataset_meta
from gamead.testing import nuscenes_fixture as fx
from gamead.types import CAMERA_NAMES, collate

pytestmark = pytest.mark.filterwarnings("ignore::gamead.data.nuscenes_sensors.CanBusMissingWarning")

STORED = (352, 128)
"""The default stored image size: the fixture's 800 x 450 JPEGs x0.44 -> 352 x 198, bottom 128 rows (top 70 cut)."""
SCALE, TOP = 0.44, 70


@pytest.fixture(scope="module")
def frames(dataset):
    """Converted frames (cameras with depth, no map) of both scenes, by scene name."""
    info, nusc = dataset
    return {name: nu.convert_scene(nusc, name, None, None, nu.ConvertConfig()) for name in info.scenes}


def _quiet_scene(name: str, num_samples: int) -> fx.SceneScript:
    """An ego driving north along x = 20 at 3 m/s from (20, 20), no agents."""
    return fx.SceneScript(
        name, fx.Path2D([(20.0, 20.0), (20.0, 60.0)]), 0.0, 3.0, num_samples, (), 1_533_000_000_000_000
    )


def _small_dataset(root, name: str, num_samples: int = 2):
    from nuscenes.nuscenes import NuScenes

    info = fx.make_nuscenes_fixture(root, scenes=[_quiet_scene(name, num_samples)])
    return info, NuScenes(info.version, str(root), verbose=False)


def _lidar_file(nusc, sample) -> str:
    return str(nusc.dataroot) + "/" + nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["filename"]


# --- the projection alone ---------------------------------------------------------------------------------------------


def test_sparse_depth_hand_computed():
    """f = 100 px, principal point (50, 25), a 100 x 50 image: each point lands on (floor(v), floor(u))."""
    k = np.array([[100.0, 0.0, 50.0], [0.0, 100.0, 25.0], [0.0, 0.0, 1.0]])
    points = np.array(
        [
            [0.0, 0.0, 10.0],  # (u, v) = (50, 25)
            [0.01, 0.01, 12.0],  # (50.08, 25.08): same pixel, farther -> hidden
            [0.0, 0.0, 0.5],  # same pixel but nearer than 1 m -> dropped
            [0.0, 0.0, -5.0],  # behind the camera -> dropped
            [1.0, 0.5, 10.0],  # (60, 30) exactly: column 60, row 30
            [-0.2, 0.0, 20.0],  # (49, 25)
            [-0.2001, 0.0, 20.0],  # (48.9995, 25): column 48
            [10.0, 0.0, 10.0],  # u = 150: outside
            [-0.51, -0.25, 1.0],  # (-1, 0): outside on the left
            [-0.5, -0.25, 1.0],  # (0, 0) at exactly 1 m: kept
            [4.99, 2.49, 10.0],  # (99.9, 49.9): the last pixel
        ]
    )
    depth = sensors.sparse_depth(points, k, (100, 50))
    assert depth.shape == (50, 100) and depth.dtype == np.float32
    expected = {(25, 50): 10.0, (30, 60): 10.0, (25, 49): 20.0, (25, 48): 20.0, (0, 0): 1.0, (49, 99): 10.0}
    assert {tuple(p) for p in np.argwhere(depth > 0)} == set(expected)
    for (row, col), z in expected.items():
        assert depth[row, col] == pytest.approx(z)
    rng = np.random.default_rng(0)
    np.testing.assert_array_equal(sensors.sparse_depth(points[rng.permutation(len(points))], k, (100, 50)), depth)
    empty = sensors.sparse_depth(np.zeros((0, 3)), k, (100, 50))
    assert empty.shape == (50, 100) and not empty.any()


def test_pcd_bin_reads_xyz_and_names_a_bad_file(tmp_path):
    cloud = np.arange(10, dtype=np.float32).reshape(2, 5)
    cloud.tofile(tmp_path / "ok.pcd.bin")
    np.testing.assert_array_equal(sensors.read_lidar_file(tmp_path / "ok.pcd.bin"), [[0, 1, 2], [5, 6, 7]])
    np.zeros(7, dtype=np.float32).tofile(tmp_path / "short.pcd.bin")
    with pytest.raises(ValueError, match=r"short\.pcd\.bin.*multiple of 5"):
        sensors.read_lidar_file(tmp_path / "short.pcd.bin")
    with pytest.raises(FileNotFoundError, match=r"absent\.pcd\.bin"):
        sensors.read_lidar_file(tmp_path / "absent.pcd.bin")


# --- the whole chain --------------------------------------------------------------------------------------------------


def test_known_lidar_point_lands_on_the_expected_pixel(tmp_path):
    """A point 10 m ahead of CAM_FRONT, 2 m left and 1 m below it (at the camera's time), written as the only point
    of the sweep, through lidar -> ego (LiDAR time) -> global -> ego (camera time) -> camera -> stored image.

    Keyframe 0: ego at (20, 20) facing north, LIDAR_TOP 0.943 m ahead and 1.84 m up, its x pointing east (the ego's
    right), y north. CAM_FRONT fires 8 ms later: the ego has moved 0.024 m north, the camera sits 1.70 m ahead and
    1.51 m up. Global point (18, 20.024 + 1.70 + 10, 0.51); in the LiDAR frame (-2, 10.781, -1.33).
    Camera frame (x right, y down, z forward): (-2, 1, 10). f = 400 / tan(35 deg) px at 800 x 450, x0.44 in the stored
    image, principal point (176, 225 x 0.44 - 70 = 29): u = 176 - 0.2 f', v = 29 + 0.1 f'.
    """
    _info, nusc = _small_dataset(tmp_path, "scene-0009")
    sample = nusc.sample[0]
    lidar_point = np.array([[-2.0, 10.0 + 1.70 + 0.024 - 0.943, 0.51 - 1.84, 100.0, 7.0]], dtype=np.float32)
    lidar_point.tofile(_lidar_file(nusc, sample))
    frame = nu.convert_scene(nusc, "scene-0009", None, None, nu.ConvertConfig())[0]
    f = SCALE * 400.0 / math.tan(math.radians(35.0))
    np.testing.assert_allclose(frame.cameras.intrinsics[0], [[f, 0, 176.0], [0, f, 29.0], [0, 0, 1]], atol=1e-9)
    u, v = 176.0 - 0.2 * f, 29.0 + 0.1 * f  # (125.73, 54.13)
    depth = frame.cameras.depth
    assert depth.shape == (6, *STORED[::-1])
    assert [tuple(p) for p in np.argwhere(depth > 0)] == [(0, int(v), int(u))]  # CAM_FRONT only, one pixel
    # 10.024 if the ego's 8 ms of motion were ignored (lidar -> ego -> camera without the global hop)
    assert depth[0, int(v), int(u)] == pytest.approx(10.0, abs=1e-5)
    points, depths, _ = nusc.explorer.map_pointcloud_to_image(sample["data"]["LIDAR_TOP"], sample["data"]["CAM_FRONT"])
    np.testing.assert_allclose(points[:2, 0] * SCALE - [0.0, TOP], [u, v], atol=1e-4)
    assert depths[0] == pytest.approx(10.0, abs=1e-4)


def _devkit_depth(nusc, sample: dict, channel: str) -> np.ndarray:
    """The stored-size depth map built from the devkit's projection (original pixels x0.44, top 70 rows cut), with a
    plain loop: the nearest depth per pixel, 0 where no point lands."""
    points, depths, _ = nusc.explorer.map_pointcloud_to_image(sample["data"]["LIDAR_TOP"], sample["data"][channel])
    out = np.zeros(STORED[::-1], dtype=np.float32)
    for x, y, z in zip(points[0] * SCALE, points[1] * SCALE - TOP, depths, strict=True):
        row, col = math.floor(y), math.floor(x)
        if row >= 0 and (out[row, col] == 0 or z < out[row, col]):
            out[row, col] = z
    return out


@pytest.mark.parametrize(("scene_name", "k"), [("scene-0001", 0), ("scene-0001", 9), ("scene-0002", 6)])
def test_depth_matches_the_devkit_projection(dataset, frames, scene_name, k):
    """Every camera's map equals the devkit's map_pointcloud_to_image rasterised alike, except on the stored pixels
    of the 1-pixel original border the devkit drops (first and last column, last row), where ours has more points."""
    _info, nusc = dataset
    sample = nu.scene_samples(nusc, scene_name)[k]
    ours = frames[scene_name][k].cameras.depth
    covered = 0
    for v, channel in enumerate(CAMERA_NAMES):
        theirs = _devkit_depth(nusc, sample, channel)
        np.testing.assert_allclose(ours[v, :-1, 1:-1], theirs[:-1, 1:-1], rtol=1e-5, err_msg=channel)
        border = theirs > 0
        border[:-1, 1:-1] = False
        np.testing.assert_allclose(ours[v][border], theirs[border], rtol=1e-5)  # kept there when the devkit has one
        covered += int((theirs > 0).sum())
    assert covered > 200


def _global_points(nusc, sample: dict) -> tuple[np.ndarray, list]:
    """(P, 3) global LiDAR points and the sample's boxes, through the devkit's own records and classes."""
    from nuscenes.utils.data_classes import LidarPointCloud
    from pyquaternion import Quaternion

    sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    cloud = LidarPointCloud.from_file(str(nusc.dataroot) + "/" + sd["filename"])
    for record in (
        nusc.get("calibrated_sensor", sd["calibrated_sensor_token"]),
        nusc.get("ego_pose", sd["ego_pose_token"]),
    ):
        cloud.rotate(Quaternion(record["rotation"]).rotation_matrix)
        cloud.translate(np.array(record["translation"]))
    return cloud.points[:3].T.astype(np.float64), nusc.get_boxes(sample["data"]["LIDAR_TOP"])


@pytest.mark.parametrize(("scene_name", "k"), [("scene-0001", 2), ("scene-0002", 8)])
def test_agent_pixels_hold_the_agent_distance(dataset, frames, scene_name, k):
    """Pixels hit by an agent's LiDAR points hold a depth within the agent's half-diagonal of its centre's distance
    along that camera's axis (never more than its own nearest point there), through the frame's stored calibration."""
    from nuscenes.utils.geometry_utils import points_in_box

    _info, nusc = dataset
    sample = nu.scene_samples(nusc, scene_name)[k]
    world, boxes = _global_points(nusc, sample)
    frame = frames[scene_name][k]
    global2pixel = frame.cameras.lidar2img() @ np.linalg.inv(nu.canonical_pose(nusc, sample["token"]))  # (V, 4, 4)
    checked = 0
    for box in boxes:
        inside = world[points_in_box(box, world.T)]
        half = float(np.linalg.norm(box.wlh)) / 2
        for v, proj in enumerate(global2pixel):
            pix = inside @ proj[:3, :3].T + proj[:3, 3]  # (p, 3): u z, v z, z
            centre_z = float(proj[2, :3] @ box.center + proj[2, 3])
            pix = pix[pix[:, 2] >= sensors.MIN_LIDAR_DEPTH]
            col, row = np.floor(pix[:, 0] / pix[:, 2]), np.floor(pix[:, 1] / pix[:, 2])
            keep = (col >= 0) & (col < STORED[0]) & (row >= 0) & (row < STORED[1])
            got = frame.cameras.depth[v, row[keep].astype(int), col[keep].astype(int)]
            assert (got > 0).all() and (got <= pix[keep, 2] + 1e-4).all()
            assert (np.abs(got - centre_z) <= half).all(), (box.name, CAMERA_NAMES[v])
            checked += int(keep.sum())
    assert checked > 50


def test_depth_is_sparse_non_negative_and_zero_without_points(frames, tmp_path):
    for scene in frames.values():
        depth = np.stack([f.cameras.depth for f in scene])  # (T, V, H, W)
        assert depth.dtype == np.float32 and np.isfinite(depth).all() and (depth >= 0).all()
        assert (depth[depth > 0] >= sensors.MIN_LIDAR_DEPTH).all()
        assert 0 < (depth > 0).mean() < 0.01
    _info, nusc = _small_dataset(tmp_path, "scene-0010", 1)
    np.zeros((0, 5), dtype=np.float32).tofile(_lidar_file(nusc, nusc.sample[0]))  # an empty sweep
    frame = nu.convert_scene(nusc, "scene-0010", None, None, nu.ConvertConfig())[0]
    assert frame.cameras.depth.shape == (6, 128, 352) and not frame.cameras.depth.any()


# --- the switch, the store and reruns ---------------------------------------------------------------------------------


def test_depth_round_trips_through_the_store_and_the_batch(dataset, frames, tmp_path):
    info, _ = dataset
    out = tmp_path / "store"
    assert nu.convert_nuscenes(info.root, info.version, out, split="fixture_first", progress=False) == ["scene-0001"]
    assert read_dataset_meta(out)["converter"]["lidar_depth"] is True
    stored = read_scene(out, "scene-0001")
    for got, want in zip(stored, frames["scene-0001"], strict=True):
        np.testing.assert_array_equal(got.cameras.depth, want.cameras.depth)
    assert collate(stored[:2]).depth.shape == (2, 6, 128, 352)


def test_lidar_depth_false_stores_no_depth_and_reads_no_lidar(tmp_path):
    info, nusc = _small_dataset(tmp_path / "nusc", "scene-0011")
    (tmp_path / "nusc" / nusc.get("sample_data", nusc.sample[1]["data"]["LIDAR_TOP"])["filename"]).unlink()
    out = tmp_path / "store"
    nu.convert_nuscenes(info.root, info.version, out, nu.ConvertConfig(lidar_depth=False), progress=False)
    assert read_dataset_meta(out)["converter"]["lidar_depth"] is False
    assert all(f.cameras.depth is None for f in read_scene(out, "scene-0011"))
    assert not (out / "scene-0011" / "depth").exists()
    with pytest.raises(FileNotFoundError, match=r"LIDAR_TOP.*sample_data"):
        nu.convert_scene(nusc, "scene-0011", None, None, nu.ConvertConfig())


def test_rerun_with_another_depth_choice_is_refused(tmp_path):
    info, _ = _small_dataset(tmp_path / "nusc", "scene-0012")
    out = tmp_path / "store"
    nu.convert_nuscenes(info.root, info.version, out, progress=False)
    with pytest.raises(ValueError, match=r"converter settings.*'lidar_depth': False"):
        nu.convert_nuscenes(info.root, info.version, out, nu.ConvertConfig(lidar_depth=False), progress=False)
    assert nu.convert_nuscenes(info.root, info.version, out, progress=False) == []  # same choice: resumes
    # no cameras: the switch changes nothing and is recorded as null
    assert nu.ConvertConfig(image_size=None).meta() == nu.ConvertConfig(image_size=None, lidar_depth=False).meta()
    assert nu.ConvertConfig(image_size=None).meta()["lidar_depth"] is None


def test_store_of_an_older_converter_counts_as_without_depth(tmp_path):
    """dataset.json written before the switch existed (no "lidar_depth"): its scenes hold no depth, so a rerun with
    lidar_depth=False resumes it and the default (depth) is refused rather than mixing scenes with and without."""
    info, _ = _small_dataset(tmp_path / "nusc", "scene-0013")
    out = tmp_path / "store"
    config = nu.ConvertConfig(lidar_depth=False)
    nu.convert_nuscenes(info.root, info.version, out, config, progress=False)
    meta = read_dataset_meta(out)
    del meta["converter"]["lidar_depth"]
    write_dataset_meta(out, meta)
    assert nu.recorded_meta(meta["converter"]) == config.meta()
    assert nu.convert_nuscenes(info.root, info.version, out, config, progress=False) == []
    with pytest.raises(ValueError, match="converter settings"):
        nu.convert_nuscenes(info.root, info.version, out, progress=False)
    old_objects = {**nu.ConvertConfig(image_size=None).meta()}
    del old_objects["lidar_depth"]
    assert nu.recorded_meta(old_objects) == nu.ConvertConfig(image_size=None).meta()
