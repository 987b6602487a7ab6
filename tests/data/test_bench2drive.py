"""The Bench2Drive path on the generated dataset: fixture -> convert -> FrameDataset, checked against the raw
annotation values by hand (CARLA's left-handed frame mirrored into ours), plus resume, a missing keyframe, a corrupt
annotation and the CLI's exit codes."""

from __future__ import annotations

import gzip
import json
import math

import numpy as np
import pytest

from gamead import cli
from gamead.data import bench2drive as b2d
from gamead.data.loader import FrameDataset
from gamead.data.store import list_scenes, read_dataset_meta, read_scene, read_scene_meta
from gamead.testing import bench2drive_fixture as fx
from gamead.types import AGENT_CLASSES, CAMERA_NAMES, MAP_CLASSES, BoxIndex, Command, EgoStatusIndex

SIZE = (64, 24)


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    root = tmp_path_factory.mktemp("b2d")
    info = fx.make_bench2drive_fixture(root / "data")
    out = root / "store"
    result = b2d.convert_bench2drive(info.root, out, b2d.ConvertConfig(image_size=SIZE), progress=False)
    return info, out, result


def _anno(info, clip, tick):
    with gzip.open(info.root / clip / "anno" / f"{tick:05d}.json.gz", "rt") as handle:
        return json.load(handle)


def _frame(out, scene, index, cameras=False):
    ds = FrameDataset(out, scenes=[scene], cameras=cameras)
    return ds[ds.index.index((scene, index))]


def test_known_box_in_the_canonical_frame(converted):
    info, out, _ = converted
    anno = _anno(info, fx.STRAIGHT_CLIP, 0)
    frame = _frame(out, fx.STRAIGHT_CLIP, 0)
    # By hand from the raw (CARLA, left-handed) values: mirror y, then into the frame at LIDAR_TOP with the ego yaw.
    ego = anno["bounding_boxes"][0]
    lidar = anno["sensors"]["LIDAR_TOP"]["location"]
    yaw = -math.radians(ego["rotation"][2])
    assert frame.ego_pose == pytest.approx([lidar[0], -lidar[1], yaw])
    parked = next(b for b in anno["bounding_boxes"] if b["id"] == str(fx.PARKED_ID))
    dx, dy = parked["center"][0] - lidar[0], -parked["center"][1] + lidar[1]
    expected_x = math.cos(yaw) * dx + math.sin(yaw) * dy
    expected_y = -math.sin(yaw) * dx + math.cos(yaw) * dy
    row = frame.agent_boxes[list(frame.agent_track_id).index(fx.PARKED_ID)]
    assert row[[BoxIndex.X, BoxIndex.Y]] == pytest.approx([expected_x, expected_y])
    # The script put it 20 m ahead of the ego's origin and 3.5 m to its RIGHT: y < 0 in our y-left frame.
    assert row[[BoxIndex.X, BoxIndex.Y]] == pytest.approx([20.0 - fx.LIDAR_POSITION[0], -3.5], abs=1e-6)
    assert row[BoxIndex.LENGTH] == pytest.approx(2 * parked["extent"][0])
    assert row[BoxIndex.WIDTH] == pytest.approx(2 * parked["extent"][1])
    assert row[BoxIndex.Z] == pytest.approx(parked["extent"][2])  # the ego's z is ground level
    # Yaw: the parked car is turned 5 degrees to the LEFT of the ego heading (counter-clockwise: positive).
    assert row[BoxIndex.YAW] == pytest.approx(math.radians(5.0))


def test_classes_filters_and_velocity(converted):
    _info, out, _ = converted
    frame = _frame(out, fx.STRAIGHT_CLIP, 2)
    by_id = dict(zip(frame.agent_track_id.tolist(), frame.agent_class.tolist(), strict=True))
    assert by_id == {
        fx.LEAD_ID: AGENT_CLASSES.index("car"),
        fx.PARKED_ID: AGENT_CLASSES.index("car"),  # a parked mesh: no base_type
        fx.WALKER_ID: AGENT_CLASSES.index("pedestrian"),
        fx.CONE_ID: AGENT_CLASSES.index("traffic_cone"),
    }  # the far truck (> 75 m) and the traffic light are dropped
    i = list(frame.agent_track_id).index(fx.LEAD_ID)
    assert frame.agent_velocity[i] == pytest.approx([4.0, 0.0], abs=1e-6)  # the annotated forward speed
    j = list(frame.agent_track_id).index(fx.WALKER_ID)
    assert frame.agent_velocity[j] == pytest.approx([0.0, 1.2], abs=1e-6)  # recorded 0: from positions instead
    # The lead car's future: 12 keyframes would run past the clip end (12 keyframes), so the tail is masked.
    assert frame.agent_future_mask[i].tolist() == [True] * 9 + [False] * 3
    lead_now = frame.agent_boxes[i, :2]
    assert frame.agent_future[i, 0] - lead_now == pytest.approx([2.0, 0.0], abs=1e-6)  # 4 m/s over 0.5 s
    assert (frame.agent_num_points >= 1).all()


def test_ego_future_history_command_status(converted):
    _info, out, _ = converted
    frame = _frame(out, fx.STRAIGHT_CLIP, 3)
    assert frame.ego_future == pytest.approx(np.stack([np.arange(1, 7) * 2.5, np.zeros(6)], -1), abs=1e-6)
    assert frame.ego_future_mask.all()
    assert frame.ego_history_mask.tolist() == [False, True, True, True]
    assert frame.ego_history[1:] == pytest.approx(np.stack([[-7.5, -5.0, -2.5], [0, 0, 0]], -1), abs=1e-6)
    assert frame.command == Command.STRAIGHT  # LANEFOLLOW
    assert frame.timestamp == pytest.approx(1.5)
    assert frame.ego_status[EgoStatusIndex.VEL_X] == pytest.approx(5.0)
    turn = _frame(out, fx.TURN_CLIP, 6)  # 3 s in: on the left arc
    assert turn.command == Command.LEFT
    assert turn.ego_future[-1, 1] > 2.0  # the future bends to the left (y > 0)
    assert turn.ego_status[EgoStatusIndex.RATE_Z] == pytest.approx(5.0 / fx.TURN_RADIUS)  # counter-clockwise > 0
    assert turn.ego_status[EgoStatusIndex.ACC_Y] == pytest.approx(25.0 / fx.TURN_RADIUS)  # towards the left
    assert turn.ego_status[EgoStatusIndex.STEERING] > 0


def test_map_and_cameras(converted):
    _info, out, _ = converted
    frame = _frame(out, fx.STRAIGHT_CLIP, 0, cameras=True)
    assert (frame.map_class == MAP_CLASSES.index("divider")).all() and len(frame.map_class) == 2
    assert sorted(frame.map_polylines[:, 0, 1].round(6).tolist()) == [-1.75, 1.75]
    cams = frame.cameras
    assert cams.names == CAMERA_NAMES and cams.images.shape == (6, SIZE[1], SIZE[0], 3)
    front = cams.sensor2ego[0]
    # CAM_FRONT sits 0.80 m ahead of the ego origin, 1.60 m up, and looks forward (camera z = our x).
    assert front[:3, 3] == pytest.approx([0.80 - fx.LIDAR_POSITION[0], 0.0, 1.60], abs=1e-6)
    assert front[:3, 2] == pytest.approx([1.0, 0.0, 0.0], abs=1e-6)
    assert front[:3, 0] == pytest.approx([0.0, -1.0, 0.0], abs=1e-6)  # camera x (image right) = our -y
    left = cams.sensor2ego[CAMERA_NAMES.index("CAM_FRONT_LEFT")]
    assert left[1, 3] > 0 and left[1, 2] > 0  # mounted on the left and looking left
    # The lead car (15 m ahead on the centre line) projects to the middle column of the front image.
    lead = frame.agent_boxes[list(frame.agent_track_id).index(fx.LEAD_ID)]
    uvw = cams.lidar2img()[0] @ np.array([lead[0], lead[1], lead[2], 1.0])
    assert uvw[0] / uvw[2] == pytest.approx(SIZE[0] / 2, abs=1e-6)


def test_missing_frame_splits_the_clip(converted):
    _info, out, result = converted
    parts = result.converted[fx.MISSING_CLIP]
    assert parts == [f"{fx.MISSING_CLIP}.p0", f"{fx.MISSING_CLIP}.p1"]
    first, second = (read_scene_meta(out / p)["generation"]["ticks"] for p in parts)
    assert first == [0, 5, 10, 15, 20] and second == [30, 35, 40, 45, 50, 55]  # 25 missing; 33 is no keyframe
    last = read_scene(out, parts[0], cameras=False)[-1]
    assert last.ego_future_mask.tolist() == [False] * 6  # nothing crosses the gap
    head = read_scene(out, parts[1], cameras=False)[0]
    assert not head.ego_history_mask.any() and head.timestamp == pytest.approx(3.0)


def test_corrupt_annotation_fails_only_its_clip(converted):
    info, out, result = converted
    assert list(result.failed) == [fx.CORRUPT_CLIP]
    assert str(info.corrupt_file) in result.failed[fx.CORRUPT_CLIP]
    assert fx.CORRUPT_CLIP in result.summary() and "\n" not in result.summary()
    assert not any(s.startswith(fx.CORRUPT_CLIP) for s in list_scenes(out))
    assert set(result.converted) == {fx.STRAIGHT_CLIP, fx.TURN_CLIP, fx.MISSING_CLIP}
    assert read_dataset_meta(out)["source"] == "bench2drive"


def test_resume_converts_nothing_new(converted):
    info, out, _ = converted
    again = b2d.convert_bench2drive(info.root, out, b2d.ConvertConfig(image_size=SIZE), progress=False)
    assert again.converted == {} and sorted(again.skipped) == sorted([fx.STRAIGHT_CLIP, fx.TURN_CLIP, fx.MISSING_CLIP])
    assert list(again.failed) == [fx.CORRUPT_CLIP]  # retried, fails again
    with pytest.raises(ValueError, match="converter settings"):
        b2d.convert_bench2drive(info.root, out, b2d.ConvertConfig(image_size=(32, 12)), progress=False)


def test_cli_exit_codes(converted, tmp_path, capsys):
    info, _, _ = converted
    out = tmp_path / "cli"
    listed = tmp_path / "clips.txt"
    listed.write_text(f"# two clips\n{fx.STRAIGHT_CLIP}\nsome/dir/{fx.CORRUPT_CLIP}\n")
    args = ["convert-bench2drive", "--dataroot", str(info.root), "--out", str(out), "--no-cameras"]
    assert cli.main([*args, "--clips", str(listed), "--workers", "2"]) == 3
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("gamead ")]  # the rest is the progress bar
    assert len(lines) == 1 and fx.CORRUPT_CLIP in lines[0] and str(info.corrupt_file) in lines[0]
    assert "Traceback" not in err
    assert list_scenes(out) == [fx.STRAIGHT_CLIP]
    listed.write_text(f"{fx.STRAIGHT_CLIP}\n")
    assert cli.main([*args, "--clips", str(listed)]) == 0
    assert "1 skipped" in capsys.readouterr().out
    listed.write_text("NoSuchClip_Town01_Route1_Weather1\n")
    assert cli.main([*args, "--clips", str(listed)]) == 2
    assert "--clips" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert cli.main(["convert-bench2drive", "--dataroot", str(empty), "--out", str(out)]) == 2
    assert "--dataroot" in capsys.readouterr().err


def test_make_fixture_cli(tmp_path):
    assert cli.main(["make-bench2drive-fixture", "--out", str(tmp_path / "d"), "--no-faults"]) == 0
    assert sorted(b2d.find_clips(tmp_path / "d")) == sorted([fx.STRAIGHT_CLIP, fx.TURN_CLIP])


@pytest.mark.parametrize("token", ["Infinity", "-Infinity", "NaN"])
def test_a_non_finite_number_is_refused_naming_file_and_field(tmp_path, token: str) -> None:
    anno = {"speed": 1.0, "bounding_boxes": [{"class": "ego_vehicle", "id": 0, "location": [0, 0, 0],
                                              "rotation": [0, 0, 0], "speed": "SPEED"}],
            "sensors": {"LIDAR_TOP": {"location": [0, 0, 1.8]}}, "command_near": 4}  # fmt: skip
    path = tmp_path / "00000.json.gz"
    with gzip.open(path, "wt", encoding="utf-8") as handle:
        handle.write(json.dumps(anno).replace('"SPEED"', token))
    message = r"00000\.json\.gz: bounding_boxes\[0\]\.speed is .*expected a finite"
    with pytest.raises(b2d.Bench2DriveError, match=message):
        b2d.read_annotation(path)


def test_a_clip_whose_frame_comes_back_replaces_its_parts(tmp_path):
    import shutil

    info = fx.make_bench2drive_fixture(tmp_path / "data")
    out = tmp_path / "store"
    cfg = b2d.ConvertConfig(image_size=SIZE)
    b2d.convert_bench2drive(info.root, out, cfg, clips=[fx.MISSING_CLIP], progress=False)
    assert [s for s in list_scenes(out)] == [f"{fx.MISSING_CLIP}.p0", f"{fx.MISSING_CLIP}.p1"]
    clip = info.root / fx.MISSING_CLIP  # the frame comes back: copied from its neighbour
    shutil.copy(clip / "anno" / f"{fx.MISSING_TICK - 5:05d}.json.gz", clip / "anno" / f"{fx.MISSING_TICK:05d}.json.gz")
    for folder in b2d.CAMERA_FOLDERS.values():
        shutil.copy(clip / "camera" / folder / f"{fx.MISSING_TICK - 5:05d}.jpg",
                    clip / "camera" / folder / f"{fx.MISSING_TICK:05d}.jpg")  # fmt: skip
    again = b2d.convert_bench2drive(info.root, out, cfg, clips=[fx.MISSING_CLIP], progress=False)
    assert again.converted == {fx.MISSING_CLIP: [fx.MISSING_CLIP]}
    assert list_scenes(out) == [fx.MISSING_CLIP]  # the parts are gone: no keyframe is stored twice


def test_a_clip_without_a_camera_folder_fails_alone(tmp_path, capsys):
    import shutil

    info = fx.make_bench2drive_fixture(tmp_path / "data")
    folder = next(iter(b2d.CAMERA_FOLDERS.values()))
    shutil.rmtree(info.root / fx.TURN_CLIP / "camera" / folder)
    out = tmp_path / "store"
    result = b2d.convert_bench2drive(info.root, out, b2d.ConvertConfig(image_size=SIZE), progress=False)
    assert fx.TURN_CLIP in result.failed and f"camera folders ['{folder}'] missing" in result.failed[fx.TURN_CLIP]
    assert fx.STRAIGHT_CLIP in result.converted  # the rest converts
    code = cli.main(["convert-bench2drive", "--dataroot", str(info.root), "--out", str(out), "--image-size",
                     str(SIZE[0]), str(SIZE[1])])  # fmt: skip
    assert code == 3 and f"camera folders ['{folder}'] missing" in capsys.readouterr().err


def test_the_fixture_is_written_whole_or_not_at_all(tmp_path, monkeypatch):
    def killed(root, *args, **kwargs):
        raise KeyboardInterrupt  # as a Ctrl-C in the middle of writing would

    monkeypatch.setattr(fx, "write_map", killed)
    with pytest.raises(KeyboardInterrupt):
        fx.make_bench2drive_fixture(tmp_path / "data")
    assert list(tmp_path.iterdir()) == []  # no half dataset, no temporary folder
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(ValueError, match="expected a new or empty folder"):
        fx.make_bench2drive_fixture(tmp_path / "full")
