"""Tests of recording: store round trip, resume after an interruption, cameras, the `gamead record` verb."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from gamead import cli
from gamead.data import record, store
from gamead.world import expert as E
from gamead.world import families
from gamead.world import world as W

TINY = {"episode_keyframes": 3}


def test_round_trip_equals_a_fresh_run(tmp_path):
    result = record.record_dataset("intersection", 2, tmp_path, world_overrides=TINY, progress=False)
    assert result["recorded"] == ["intersection-000000", "intersection-000001"]
    assert store.list_scenes(tmp_path) == result["recorded"]
    # the world is seeded: driving episode 1 again gives the frames that were stored
    world = W.World(families.family_config("intersection", **TINY))
    E.run_episode(world, E.Expert(), E.episode_seed(0, "intersection", 1))
    fresh = world.frames("intersection-000001")
    stored = store.read_scene(tmp_path, "intersection-000001")
    assert len(stored) == len(fresh) == world.keyframe + 1
    for a, b in zip(stored, fresh, strict=True):
        assert a.scene_id == b.scene_id and a.frame_index == b.frame_index and int(a.command) == int(b.command)
        for name, value in b.array_fields().items():
            np.testing.assert_allclose(getattr(a, name), value, rtol=1e-6, atol=1e-5, err_msg=name)
    stats = result["stats"]["intersection"]
    assert stats["episodes"] == 2 and 0.0 <= stats["collision_pct"] <= 100.0


def test_resume_runs_only_the_missing_scenes(tmp_path):
    first = record.record_dataset("roundabout", 2, tmp_path, world_overrides=TINY, progress=False)
    assert first["recorded"] == ["roundabout-000000", "roundabout-000001"]
    shutil.rmtree(tmp_path / "roundabout-000000")  # an interrupted / lost scene
    again = record.record_dataset("roundabout", 3, tmp_path, world_overrides=TINY, progress=False, workers=2)
    assert again["recorded"] == ["roundabout-000000", "roundabout-000002"]
    assert again["skipped"] == ["roundabout-000001"]
    assert store.list_scenes(tmp_path) == ["roundabout-000000", "roundabout-000001", "roundabout-000002"]
    assert again["stats"]["roundabout"]["episodes"] == 3
    assert record.record_dataset("roundabout", 3, tmp_path, world_overrides=TINY, progress=False)["recorded"] == []


def test_cameras_are_rendered_and_stored(tmp_path):
    record.record_dataset(
        "merge",
        1,
        tmp_path,
        cameras=True,
        resolution=(96, 48),
        world_overrides={"episode_keyframes": 1},
        progress=False,
    )
    frames = store.read_scene(tmp_path, "merge-000000")
    cams = frames[0].cameras
    assert cams is not None and cams.images.shape == (6, 48, 96, 3)
    assert cams.images.std() > 5  # road, sky and cars, not a blank image
    assert cams.intrinsics.shape == (6, 3, 3) and cams.sensor2ego.shape == (6, 4, 4)
    assert cams.depth.shape == (6, 48, 96) and cams.depth.dtype == np.float32  # recorded by default
    assert (cams.depth == 0).any() and cams.depth.max() > 10.0  # sky, and the ground far below the horizon
    assert (tmp_path / "merge-000000" / "depth" / "000000.npz").is_file()
    # num_points: the LiDAR proxy of the same episode without cameras, zero where the cameras see too little
    record.record_dataset("merge", 1, tmp_path / "plain", world_overrides={"episode_keyframes": 1}, progress=False)
    plain = store.read_scene(tmp_path / "plain", "merge-000000")
    for cam_frame, obj_frame in zip(frames, plain, strict=True):
        kept = cam_frame.agent_num_points > 0
        np.testing.assert_array_equal(cam_frame.agent_num_points[kept], obj_frame.agent_num_points[kept])
        assert (obj_frame.agent_num_points >= cam_frame.agent_num_points).all()


def test_families_and_bad_input():
    assert record.families_of("all") == list(families.FAMILIES)
    assert record.scene_id("highway", 12) == "highway-000012"
    with pytest.raises(ValueError, match="family"):
        record.families_of("parking")
    with pytest.raises(ValueError, match="num_scenes"):
        record.record_dataset("merge", -1, "/nonexistent", progress=False)


def test_cli_record_verb(tmp_path, capsys):
    out = tmp_path / "ds"
    code = cli.main(["record", "--family", "highway", "--scenes", "1", "--out", str(out), "--keyframes", "2"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "recorded 1 scenes" in printed and "| highway | 1 |" in printed
    assert store.list_scenes(out) == ["highway-000000"]
    assert store.read_dataset_meta(out)["source"] == "world"
