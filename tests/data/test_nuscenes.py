"""The nuScenes path on the generated dataset: the fixture loads with the devkit, and the converter's frames carry
hand-checkable coordinates, masks, commands, CAN status, map elements and camera calibration."""

from __future__ import annotations

import math
import warnings

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from nuscenes.eval.detection.utils import category_to_detection_name

from gamead.data import nuscenes as nu
from gamead.data import nuscenes_poses as poses
from gamead.data import nuscenes_sensors as sensors
from gamead.data.store import list_scenes, read_dataset_meta, read_scene
from gamead.testing import nuscenes_fixture as fx
from gamead.types import (
    AGENT_CLASSES,
    CAMERA_NAMES,
    MAP_CLASSES,
    MAP_POINTS,
    BoxIndex,
    Command,
    EgoStatusIndex,
    collate,
    empty_frame,
)

pytestmark = pytest.mark.filterwarnings("ignore::gamead.data.nuscenes_sensors.CanBusMissingWarning")


@pytest.fixture(scope="module")
def geometry(dataset):
    from nuscenes.map_expansion.map_api import NuScenesMap

    info, _ = dataset
    return nu.MapGeometry(NuScenesMap(str(info.root), info.location))


@pytest.fixture(scope="module")
def scenes(dataset, geometry):
    """Converted frames of both scenes without cameras, by scene name."""
    info, nusc = dataset
    can = sensors.open_can_bus(info.root)
    config = nu.ConvertConfig(image_size=None)
    return {name: nu.convert_scene(nusc, name, geometry, can, config) for name in info.scenes}


def _script(name):
    return next(s for s in fx.default_scenes() if s.name == name)


def _expected_canonical(scene, agent_name, k):
    """Hand computation from the scripted world: agent centre in the frame at the LiDAR, ego heading."""
    t = k * fx.KEYFRAME_US / 1e6
    ex, ey, eyaw = scene.ego(t)
    c, s = math.cos(eyaw), math.sin(eyaw)
    ox, oy = ex + c * fx.LIDAR_TRANSLATION[0], ey + s * fx.LIDAR_TRANSLATION[0]
    agent = next(a for a in scene.agents if a.name == agent_name)
    ax, ay, ayaw = agent.pose(t)
    dx, dy = ax - ox, ay - oy
    return np.array([c * dx + s * dy, -s * dx + c * dy]), (ayaw - eyaw + math.pi) % (2 * math.pi) - math.pi


# --- the generated dataset --------------------------------------------------------------------------------------------


def test_fixture_loads_with_devkit(dataset):
    from nuscenes.can_bus.can_bus_api import NuScenesCanBus
    from nuscenes.utils.data_classes import LidarPointCloud

    info, nusc = dataset
    for table in fx._Tables.NAMES:
        assert len(getattr(nusc, table)) > 0, table
    assert len(nusc.scene) == 2 and len(nusc.sample) == sum(s.num_samples for s in fx.default_scenes())
    sample = nusc.sample[3]
    assert set(sample["data"]) == {*CAMERA_NAMES, "LIDAR_TOP"}
    for channel in CAMERA_NAMES:
        sd = nusc.get("sample_data", sample["data"][channel])
        image = cv2.imread(str(info.root / sd["filename"]))
        assert image.shape == (sd["height"], sd["width"], 3)
    cloud = LidarPointCloud.from_file(str(info.root / nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["filename"]))
    assert cloud.points.shape[0] == 4 and cloud.points.shape[1] > 200
    spanning = [i for i in nusc.instance if i["nbr_annotations"] > 1]
    assert len(spanning) >= 10
    assert any(a["attribute_tokens"] for a in nusc.sample_annotation)
    assert {a["visibility_token"] for a in nusc.sample_annotation} >= {"1", "3", "4"}
    can = NuScenesCanBus(dataroot=str(info.root))
    assert len(can.get_messages("scene-0001", "pose")) > 100
    with pytest.raises(FileNotFoundError):
        can.get_messages("scene-0002", "pose")


def test_fixture_map_loads_with_devkit(dataset):
    from nuscenes.map_expansion.bitmap import BitMap
    from nuscenes.map_expansion.map_api import NuScenesMap

    info, _ = dataset
    m = NuScenesMap(str(info.root), info.location)
    for layer in ("lane", "lane_connector", "road_segment", "lane_divider", "road_divider", "ped_crossing"):
        assert len(getattr(m, layer)) > 0, layer
    lane = info.map_tokens["lane_east_inner_w"]
    assert m.get_closest_lane(120.0, fx.lane_y(1, 0)) == lane
    points = np.array(m.discretize_lanes([lane], 5.0)[lane])
    np.testing.assert_allclose(points[:, 1], fx.lane_y(1, 0))  # east along y = 148.25
    np.testing.assert_allclose(points[[0, -1], 0], [0.0, fx.CENTER[0] - fx.LANE_WIDTH])
    turn = np.array(
        m.discretize_lanes([info.map_tokens["connector_east_inner_left"]], 1.0)[
            info.map_tokens["connector_east_inner_left"]
        ]
    )
    np.testing.assert_allclose(turn[-1, :2], [fx.lane_x(1), fx.CENTER[1] + 2 * fx.LANE_WIDTH], atol=1e-6)
    assert BitMap(str(info.root), info.location, "basemap").image.shape == (300, 300)


def test_lidar_point_counts_match_the_sweep(dataset):
    """num_lidar_pts equals the points of the .pcd.bin inside the box, read back through the devkit's LiDAR frame."""
    from nuscenes.utils.data_classes import LidarPointCloud
    from nuscenes.utils.geometry_utils import points_in_box

    _info, nusc = dataset
    sample = nusc.sample[5]
    path, boxes, _ = nusc.get_sample_data(sample["data"]["LIDAR_TOP"])  # boxes in the LIDAR_TOP frame
    cloud = LidarPointCloud.from_file(path).points[:3]
    by_token = {a: nusc.get("sample_annotation", a) for a in sample["anns"]}
    assert any(r["num_lidar_pts"] == 0 for r in by_token.values())
    for box in boxes:
        assert int(points_in_box(box, cloud).sum()) == by_token[box.token]["num_lidar_pts"]


# --- coordinate conversions -------------------------------------------------------------------------------------------


def test_box_conversion_hand_computed():
    """Ego at (100, 50) facing north; the LiDAR 0.943 m ahead -> canonical origin (100, 50.943), x north, y west."""
    ego = {"translation": [100.0, 50.0, 0.0], "rotation": poses.yaw_quaternion(math.pi / 2)}
    lidar = {"translation": [0.943, 0.0, 1.84], "rotation": list(fx.LIDAR_ROTATION)}
    c2g = poses.canonical_from_lidar(ego, lidar)
    np.testing.assert_allclose(poses.pose2d(c2g), [100.0, 50.943, math.pi / 2], atol=1e-12)
    # 10 m north of the LiDAR, 5 m west, heading north-west (135 deg): 10 m ahead, 5 m left, yaw 45 deg.
    box = poses.global_box_to_canonical(
        [95.0, 60.943, 0.8], [1.9, 4.5, 1.6], poses.yaw_quaternion(math.radians(135)), c2g
    )
    np.testing.assert_allclose(box[[BoxIndex.X, BoxIndex.Y, BoxIndex.Z]], [10.0, 5.0, 0.8], atol=1e-9)
    np.testing.assert_allclose(box[[BoxIndex.LENGTH, BoxIndex.WIDTH, BoxIndex.HEIGHT]], [4.5, 1.9, 1.6])
    assert box[BoxIndex.YAW] == pytest.approx(math.pi / 4)
    translation, size, rotation = poses.canonical_box_to_global(box, c2g)
    np.testing.assert_allclose(translation, [95.0, 60.943, 0.8], atol=1e-9)
    np.testing.assert_allclose(size, [1.9, 4.5, 1.6])
    assert poses.quaternion_yaw(rotation) == pytest.approx(math.radians(135))
    # velocity 3 m/s west (global) = 3 m/s to the left of an ego facing north
    np.testing.assert_allclose(poses.rotate_velocity(np.array([-3.0, 0.0]), math.pi / 2), [0.0, 3.0], atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(
    ego=st.tuples(st.floats(-500, 500), st.floats(-500, 500), st.floats(-math.pi, math.pi)),
    box=st.tuples(st.floats(-80, 80), st.floats(-80, 80), st.floats(-2, 4), st.floats(-math.pi, math.pi)),
)
def test_box_conversion_round_trip(ego, box):
    """global -> canonical -> global is the identity, and distances to the canonical origin are preserved."""
    ego_pose = {"translation": [ego[0], ego[1], 0.3], "rotation": poses.yaw_quaternion(ego[2])}
    c2g = poses.canonical_from_lidar(ego_pose, {"translation": list(fx.LIDAR_TRANSLATION), "rotation": [1, 0, 0, 0]})
    translation = [ego[0] + box[0], ego[1] + box[1], box[2]]
    local = poses.global_box_to_canonical(translation, [2.0, 4.0, 1.5], poses.yaw_quaternion(box[3]), c2g)
    back, size, rotation = poses.canonical_box_to_global(local, c2g)
    np.testing.assert_allclose(back, translation, atol=1e-6)
    np.testing.assert_allclose(size, [2.0, 4.0, 1.5])
    assert math.cos(poses.quaternion_yaw(rotation) - box[3]) == pytest.approx(1.0)
    origin = poses.pose2d(c2g)
    assert np.hypot(*local[:2]) == pytest.approx(math.dist(translation[:2], origin[:2]), abs=1e-6)
    assert local[BoxIndex.Z] == pytest.approx(box[2] - 0.3)


def test_canonical_is_lidar_top_turned_90_degrees(dataset, scenes):
    """The devkit's LIDAR_TOP boxes (x right, y forward) are our boxes turned: x = lidar y, y = -lidar x."""
    _info, nusc = dataset
    frames = scenes["scene-0002"]
    for k in (0, 6):
        sample = nu.scene_samples(nusc, "scene-0002")[k]
        _, boxes, _ = nusc.get_sample_data(sample["data"]["LIDAR_TOP"])
        lidar_xy = {
            nusc.getind("instance", nusc.get("sample_annotation", b.token)["instance_token"]): b.center for b in boxes
        }
        frame = frames[k]
        for track, box in zip(frame.agent_track_id, frame.agent_boxes, strict=True):
            lx, ly, lz = lidar_xy[int(track)]
            np.testing.assert_allclose(box[[BoxIndex.X, BoxIndex.Y]], [ly, -lx], atol=1e-6)
            assert box[BoxIndex.Z] == pytest.approx(lz + fx.LIDAR_TRANSLATION[2], abs=1e-6)


@pytest.mark.parametrize(
    ("scene_name", "agent", "k"),
    [
        ("scene-0001", "lead_car", 0),
        ("scene-0001", "walker", 7),
        ("scene-0002", "south_car", 5),
        ("scene-0002", "bus", 8),
    ],
)
def test_converted_boxes_match_the_scripted_world(scenes, dataset, scene_name, agent, k):
    _info, nusc = dataset
    scene = _script(scene_name)
    xy, yaw = _expected_canonical(scene, agent, k)
    frame = scenes[scene_name][k]
    track = nusc.getind("instance", fx.token("instance", scene_name, agent))
    i = int(np.flatnonzero(frame.agent_track_id == track)[0])
    np.testing.assert_allclose(frame.agent_boxes[i, [BoxIndex.X, BoxIndex.Y]], xy, atol=1e-6)
    assert math.cos(frame.agent_boxes[i, BoxIndex.YAW] - yaw) == pytest.approx(1.0)
    a = next(a for a in scene.agents if a.name == agent)
    eyaw = scene.ego(k * 0.5)[2]
    world_v = a.speed * np.array([math.cos(a.pose(k * 0.5)[2]), math.sin(a.pose(k * 0.5)[2])])
    np.testing.assert_allclose(frame.agent_velocity[i], poses.rotate_velocity(world_v, eyaw), atol=1e-6)
    assert AGENT_CLASSES[frame.agent_class[i]] == category_to_detection_name(a.category)


def test_non_detection_categories_are_dropped_and_track_ids_stable(scenes):
    frames = scenes["scene-0001"]
    assert all(f.num_agents == len(set(f.agent_track_id.tolist())) for f in frames)
    lead = frames[0].agent_track_id[0]
    assert all(lead in f.agent_track_id for f in frames)
    # 9 scripted agents, one of them a dog (category "animal", not a detection class)
    assert frames[5].num_agents == 8
    assert (frames[0].agent_num_points == 0).any()


def test_single_annotation_instance_gets_zero_velocity(scenes, dataset):
    _, nusc = dataset
    frame = scenes["scene-0002"][4]
    track = nusc.getind("instance", fx.token("instance", "scene-0002", "glimpse"))
    i = int(np.flatnonzero(frame.agent_track_id == track)[0])
    np.testing.assert_array_equal(frame.agent_velocity[i], [0.0, 0.0])  # the devkit says NaN
    assert not frame.agent_future_mask[i].any()
    assert track not in scenes["scene-0002"][5].agent_track_id


# --- masks, command, ego status ---------------------------------------------------------------------------------------


def test_command_and_masks_at_scene_end(scenes):
    for frames in scenes.values():
        last = frames[-1]
        assert not last.ego_future_mask.any()
        np.testing.assert_allclose(last.ego_future, 0.0, atol=1e-9)  # the last valid pose (itself) repeated
        assert last.command == Command.STRAIGHT
        near_end = frames[-3]
        np.testing.assert_array_equal(near_end.ego_future_mask, [True, True, False, False, False, False])
        np.testing.assert_allclose(near_end.ego_future[2:], np.repeat(near_end.ego_future[1:2], 4, 0))
        assert not frames[0].ego_history_mask.any()
        np.testing.assert_array_equal(frames[2].ego_history_mask, [False, False, True, True])
        assert not frames[-1].agent_future_mask.any()
    straight = scenes["scene-0001"]
    assert all(f.command == Command.STRAIGHT for f in straight)
    np.testing.assert_allclose(straight[0].ego_future[:, 0], 8.0 * 0.5 * np.arange(1, 7), atol=1e-9)
    np.testing.assert_allclose(straight[3].ego_history[:, 0], [-12.0, -12.0, -8.0, -4.0], atol=1e-9)
    assert Command.LEFT in {f.command for f in scenes["scene-0002"]}
    # agent futures: "oncoming" is annotated in keyframes 0..10, so from keyframe 8 only 2 future steps are valid
    frame = straight[8]
    i = int(np.flatnonzero(frame.agent_velocity[:, 0] < -8)[0])
    np.testing.assert_array_equal(frame.agent_future_mask[i], [True, True] + [False] * 10)
    np.testing.assert_allclose(frame.agent_future[i, 0] - frame.agent_boxes[i, :2], [-9 * 0.5, 0.0], atol=1e-6)


def test_ego_status_from_can_bus(scenes):
    status = np.stack([f.ego_status for f in scenes["scene-0001"]])
    np.testing.assert_allclose(status[:, EgoStatusIndex.VEL_X], 8.0)
    np.testing.assert_allclose(status[:, EgoStatusIndex.ACC_Z], 9.81)
    np.testing.assert_allclose(status[:, EgoStatusIndex.STEERING], 0.0)


def test_can_absent_path_warns_once_per_scene(dataset, geometry):
    info, nusc = dataset
    can = sensors.open_can_bus(info.root)
    config = nu.ConvertConfig(image_size=None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        frames = nu.convert_scene(nusc, "scene-0002", geometry, can, config)
        nu.convert_scene(nusc, "scene-0001", geometry, can, config)
    missing = [w for w in caught if issubclass(w.category, sensors.CanBusMissingWarning)]
    assert len(missing) == 1 and "scene-0002" in str(missing[0].message)
    assert all(not f.ego_status.any() for f in frames)
    with pytest.warns(sensors.CanBusMissingWarning, match="scene-0001"):
        frames = nu.convert_scene(nusc, "scene-0001", None, None, config)  # no can_bus directory at all
    assert all(not f.ego_status.any() and f.num_map == 0 for f in frames)


# --- map --------------------------------------------------------------------------------------------------------------


def test_known_lane_divider_and_boundaries_extracted(scenes):
    frame = scenes["scene-0001"][0]  # ego at x = 110 in the inner eastbound lane, y = 148.25; origin 0.943 m ahead
    dividers = frame.map_polylines[frame.map_class == MAP_CLASSES.index("divider")]
    lane_divider = [p for p in dividers if np.allclose(p[:, 1], 146.5 - 148.25)]
    assert len(lane_divider) == 1  # between the two eastbound lanes, clipped to the 60 m patch
    np.testing.assert_allclose(lane_divider[0][:, 0], np.linspace(-30.0, 30.0, MAP_POINTS), atol=1e-9)
    boundaries = frame.map_polylines[frame.map_class == MAP_CLASSES.index("boundary")]
    edges = sorted(float(p[0, 1]) for p in boundaries if np.ptp(p[:, 1]) < 1e-9)
    np.testing.assert_allclose(edges, [143.0 - 148.25, 157.0 - 148.25])
    assert (np.abs(frame.map_polylines) <= np.array([30.0, 15.0]) + 1e-9).all()


def test_overlapping_crossings_are_merged(scenes):
    frame = scenes["scene-0001"][6]  # the intersection is inside the patch
    crossings = frame.map_polylines[frame.map_class == MAP_CLASSES.index("ped_crossing")]
    assert len(crossings) == 3  # west, east, and the two south halves as one outline


def test_map_far_from_roads_is_empty(geometry):
    polylines, classes = nu.map_polylines(geometry, np.array([20.0, 20.0, 0.3]))
    assert polylines.shape == (0, MAP_POINTS, 2) and classes.shape == (0,)
    frame = empty_frame()
    frame.map_polylines, frame.map_class = polylines, classes
    frame.validate()


# --- cameras ----------------------------------------------------------------------------------------------------------


def test_resize_crop_intrinsics_hand_computed():
    k = np.array([[1266.0, 0.0, 816.0], [0.0, 1266.0, 491.0], [0.0, 0.0, 1.0]])
    image = np.zeros((900, 1600, 3), dtype=np.uint8)
    image[600:610, 1000:1010] = 255
    out, k2 = sensors.resize_crop(image, k, (704, 256))
    assert out.shape == (256, 704, 3)
    np.testing.assert_allclose(k2, [[1266 * 0.44, 0, 816 * 0.44], [0, 1266 * 0.44, 491 * 0.44 - 140], [0, 0, 1]])
    ys, xs = np.nonzero(out[..., 0] > 128)
    assert xs.mean() == pytest.approx(1005 * 0.44, abs=1.0) and ys.mean() == pytest.approx(605 * 0.44 - 140, abs=1.0)
    with pytest.raises(ValueError, match="--image-size 704 500"):
        sensors.resize_crop(image, k, (704, 500))


def test_camera_calibration_projects_box_onto_its_pixels(dataset, geometry):
    """The static truck's centre, projected with the stored lidar2img, lands on truck-coloured pixels."""
    _info, nusc = dataset
    frames = nu.convert_scene(nusc, "scene-0001", geometry, None, nu.ConvertConfig())
    hits = 0
    for frame in frames[::3]:
        cams = frame.cameras
        assert cams.images.shape == (6, 128, 352, 3)
        truck = frame.agent_boxes[frame.agent_class == AGENT_CLASSES.index("truck")][0]
        centre = np.array([*truck[:3], 1.0])
        for v, l2i in enumerate(cams.lidar2img()):
            p = l2i @ centre
            if p[2] <= 0:
                continue
            u, w = p[0] / p[2], p[1] / p[2]
            if 2 <= u < 350 and 2 <= w < 126:
                colour = cams.images[v, int(w), int(u)].astype(float)
                assert np.abs(colour - fx.CLASS_COLOURS["vehicle.truck"]).max() < 60, (frame.frame_index, v, colour)
                hits += 1
    assert hits >= 3


# --- the whole conversion ---------------------------------------------------------------------------------------------


def test_convert_nuscenes_writes_valid_store_and_resumes(dataset, tmp_path):
    info, _ = dataset
    out = tmp_path / "store"
    config = nu.ConvertConfig(workers=2)
    done = nu.convert_nuscenes(info.root, info.version, out, config, progress=False)
    assert done == list(info.scenes) == list_scenes(out)
    assert read_dataset_meta(out)["source"] == "nuscenes"
    frames = read_scene(out, "scene-0002")
    assert len(frames) == _script("scene-0002").num_samples
    for frame in frames:
        frame.validate()
        assert frame.cameras.images.shape == (6, 128, 352, 3) and frame.source == "nuscenes"
    batch = collate(frames[:4]).validate()
    assert batch.images.shape == (4, 6, 3, 128, 352)
    stamp = (out / "scene-0001" / "frames.npz").stat().st_mtime_ns
    assert nu.convert_nuscenes(info.root, info.version, out, config, progress=False) == []
    assert (out / "scene-0001" / "frames.npz").stat().st_mtime_ns == stamp
    with pytest.raises(ValueError, match="converter settings"):
        nu.convert_nuscenes(info.root, info.version, out, nu.ConvertConfig(image_size=None), progress=False)
    assert nu.convert_nuscenes(
        info.root,
        info.version,
        tmp_path / "first",
        nu.ConvertConfig(image_size=None),
        split="fixture_first",
        progress=False,
    ) == ["scene-0001"]


def test_scene_without_agents_converts(tmp_path):
    from nuscenes.nuscenes import NuScenes

    scene = fx.SceneScript(
        "scene-0007", fx.Path2D([(20.0, 20.0), (20.0, 60.0)]), 0.0, 3.0, 8, (), 1_533_000_000_000_000
    )
    info = fx.make_nuscenes_fixture(tmp_path, fx.FixtureConfig(image_size=(352, 198)), scenes=[scene])
    nusc = NuScenes(info.version, str(tmp_path), verbose=False)
    with pytest.warns(sensors.CanBusMissingWarning):
        frames = nu.convert_scene(nusc, "scene-0007", None, sensors.open_can_bus(tmp_path), nu.ConvertConfig())
    assert len(frames) == 8 and all(f.num_agents == 0 and f.future_boxes.shape == (6, 0, 5) for f in frames)
    assert frames[0].cameras.images.shape == (6, 128, 352, 3)


def test_missing_camera_image_names_the_file(tmp_path):
    from nuscenes.nuscenes import NuScenes

    scene = fx.SceneScript(
        "scene-0008", fx.Path2D([(20.0, 20.0), (20.0, 60.0)]), 0.0, 3.0, 2, (), 1_533_000_000_000_000
    )
    info = fx.make_nuscenes_fixture(tmp_path, fx.FixtureConfig(image_size=(352, 198)), scenes=[scene])
    nusc = NuScenes(info.version, str(tmp_path), verbose=False)
    sd = nusc.get("sample_data", nusc.sample[1]["data"]["CAM_BACK"])
    (tmp_path / sd["filename"]).unlink()
    with pytest.raises(FileNotFoundError, match="CAM_BACK"):
        nu.convert_scene(nusc, "scene-0008", None, None, nu.ConvertConfig())
    with pytest.raises(ValueError, match="workers"):
        nu.ConvertConfig(workers=0)


def test_cli_make_fixture_and_convert(tmp_path, capsys):
    from gamead import cli

    assert cli.main(["make-nuscenes-fixture", str(tmp_path / "nusc")]) == 0
    args = ["convert-nuscenes", "--dataroot", str(tmp_path / "nusc"), "--version", "v1.0-mini"]
    assert cli.main([*args, "--out", str(tmp_path / "store"), "--no-cameras", "--split", "fixture_first"]) == 0
    assert list_scenes(tmp_path / "store") == ["scene-0001"]
    assert "converted 1 scenes" in capsys.readouterr().out
    assert cli.main([*args, "--out", str(tmp_path / "bad"), "--split", "no_such_split"]) == 2
    flat = ["--out", str(tmp_path / "nodepth"), "--split", "fixture_first", "--image-size", "64", "32"]
    assert cli.main([*args, *flat, "--no-lidar-depth"]) == 0  # cameras without their LiDAR depth maps
    assert (tmp_path / "nodepth" / "scene-0001" / "images").is_dir()
    assert not (tmp_path / "nodepth" / "scene-0001" / "depth").exists()


def test_fixture_scene_table_builds_the_scripted_scenes():
    paths = fx.named_paths()
    for record in fx.SCENES:
        assert record.ego_path in paths
        for agent in record.agents:  # a named path to drive, or a parked pose (standing still)
            assert agent.path in paths if isinstance(agent.path, str) else (len(agent.path) == 3 and agent.speed == 0)
    straight, turn = fx.default_scenes()
    assert (straight.name, turn.name) == ("scene-0001", "scene-0002")
    assert [a.name for a in turn.agents] == ["south_car", "bus", "moto", "stander", "glimpse"]
    truck = next(a for a in straight.agents if a.name == "truck")
    assert truck.pose(3.0) == pytest.approx((130.0, 159.5, math.pi))
    assert straight.ego(0.0) == pytest.approx((110.0, fx.lane_y(1, 0), 0.0))


def test_an_image_too_short_for_the_size_says_what_it_has_and_what_fits() -> None:
    import numpy as np

    from gamead.data.nuscenes_sensors import resize_crop

    image, k = np.zeros((90, 160, 3), dtype=np.uint8), np.eye(3)
    with pytest.raises(
        ValueError,
        match=r"--image-size 160 160 \(width height\): a 160 x 90 \(width x height\) camera "
        r"image resized to width 160 has 90 rows, fewer than the 160 asked for; ask "
        r"for at most 90 rows",
    ):
        resize_crop(image, k, (160, 160))
    out, _ = resize_crop(image, k, (160, 90))
    assert out.shape == (90, 160, 3)
