"""Reruns of `gamead record` never lie (issue 10, item 4) and writers clean up after killed ones (item 9).

Each scene's scene.json carries the parameters that produced it; a rerun with other ones is refused, naming the flags,
and dataset.json only ever states what its scenes were recorded with.
"""

from __future__ import annotations

import json
import os
import shutil

import pytest

from gamead import cli
from gamead.data import record, store
from gamead.world import expert as E

TINY = {"episode_keyframes": 2}


def _record(out, family="intersection", scenes=1, **kwargs):
    kwargs.setdefault("world_overrides", TINY)
    return record.record_dataset(family, scenes, out, progress=False, **kwargs)


def _dataset_json(out) -> dict:
    return json.loads((out / "dataset.json").read_text())


def test_scenes_carry_their_generation_parameters(tmp_path):
    _record(tmp_path, scenes=2, seed=3)
    gen = store.read_scene_meta(tmp_path / "intersection-000001")["generation"]
    assert gen == {
        "family": "intersection",
        "index": 1,
        "seed": 3,
        "world_seed": E.episode_seed(3, "intersection", 1),
        "cameras": False,
        "resolution": None,
        "depth": None,
        "world_overrides": {"episode_keyframes": 2},
    }
    log = json.loads((tmp_path / "expert_log" / "intersection-000001.json").read_text())
    assert log["generation"] == gen


@pytest.mark.parametrize(
    ("change", "fragments"),
    [
        ({"seed": 7}, ["--seed 0", "--seed 7"]),
        ({"cameras": True, "resolution": (96, 48)}, ["--cameras off", "--cameras on"]),
        ({"world_overrides": {"episode_keyframes": 3}}, ["--keyframes 2", "--keyframes 3"]),
    ],
)
def test_rerun_with_other_parameters_is_refused_and_dataset_json_keeps_the_truth(tmp_path, change, fragments):
    _record(tmp_path, scenes=2)
    before = _dataset_json(tmp_path)
    with pytest.raises(ValueError) as err:
        _record(tmp_path, scenes=3, **change)
    message = str(err.value)
    assert message.startswith(str(tmp_path)) and "2 scenes there (e.g. intersection-000000)" in message
    for fragment in fragments:
        assert fragment in message
    assert "another --out" in message
    assert _dataset_json(tmp_path) == before and before["seed"] == 0 and before["cameras"] is False
    assert store.list_scenes(tmp_path) == ["intersection-000000", "intersection-000001"]  # nothing recorded


def test_resolution_counts_only_with_cameras(tmp_path):
    _record(tmp_path, cameras=True, resolution=(96, 48), world_overrides={"episode_keyframes": 1})
    with pytest.raises(ValueError, match="--resolution 96 48; this run asks for --resolution 64 32"):
        _record(tmp_path, cameras=True, resolution=(64, 32), world_overrides={"episode_keyframes": 1})
    other = tmp_path / "plain"
    _record(other, resolution=(96, 48))
    assert _record(other, resolution=(64, 32))["skipped"] == ["intersection-000000"]  # no images: same scenes


CAMERAS = {"cameras": True, "resolution": (32, 16), "world_overrides": {"episode_keyframes": 1}}


def test_depth_is_recorded_by_default_and_counts_only_with_cameras(tmp_path):
    _record(tmp_path, **CAMERAS)
    assert store.read_scene_meta(tmp_path / "intersection-000000")["generation"]["depth"] is True
    assert _dataset_json(tmp_path)["depth"] is True
    with pytest.raises(ValueError, match=r"recorded with depth \(no --no-depth\); this run asks for --no-depth"):
        _record(tmp_path, depth=False, **CAMERAS)
    plain = tmp_path / "plain"
    _record(plain)
    assert _dataset_json(plain)["depth"] is None
    assert _record(plain, depth=False)["skipped"] == ["intersection-000000"]  # no images: same scenes


def test_camera_scenes_of_an_older_gamead_count_as_without_depth_and_visibility(tmp_path):
    """Before depth and the visibility rule, camera scenes had no depth and num_points from the LiDAR proxy alone:
    a rerun asking for either is refused."""
    _record(tmp_path, depth=False, **CAMERAS)
    meta_path = tmp_path / "intersection-000000" / "scene.json"
    meta = json.loads(meta_path.read_text())
    del meta["generation"]["depth"]  # as written before depth was a recording option
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(ValueError) as err:
        _record(tmp_path, scenes=2, **CAMERAS)
    message = str(err.value)
    assert "recorded with --no-depth, world override min_visible_pixels 0;" in message
    assert "asks for depth (no --no-depth), world override min_visible_pixels default" in message
    older = {**CAMERAS, "world_overrides": {**CAMERAS["world_overrides"], "min_visible_pixels": 0}}
    assert _record(tmp_path, scenes=2, depth=False, **older)["skipped"] == ["intersection-000000"]


def test_same_parameters_add_scenes_and_families_and_dataset_json_lists_them(tmp_path):
    _record(tmp_path, scenes=1)
    assert _dataset_json(tmp_path)["families"] == ["intersection"]
    again = _record(tmp_path, scenes=2)
    assert again["recorded"] == ["intersection-000001"] and again["skipped"] == ["intersection-000000"]
    _record(tmp_path, family="roundabout", scenes=1)
    meta = _dataset_json(tmp_path)
    assert meta["families"] == ["intersection", "roundabout"]
    assert meta["seed"] == 0 and meta["cameras"] is False and meta["resolution"] is None
    assert meta["world_overrides"] == TINY and meta["source"] == "world"
    with pytest.raises(ValueError, match=r"--seed 0.*--seed 5"):  # another family, but the store's scenes differ
        _record(tmp_path, family="merge", scenes=1, seed=5)


def test_overrides_equal_to_the_default_describe_the_same_scenes(tmp_path):
    default = record.SceneJob("merge", 0, 0, str(tmp_path)).generation()
    explicit = record.SceneJob("merge", 0, 0, str(tmp_path), world_overrides=(("episode_keyframes", 40),))
    assert explicit.generation() == default and default["world_overrides"] == {}
    with pytest.raises(ValueError, match=r"world_overrides: unknown WorldConfig fields \['keyframes'\]"):
        _record(tmp_path, world_overrides={"keyframes": 2})


def test_scenes_of_an_older_gamead_are_checked_against_dataset_json(tmp_path):
    _record(tmp_path, scenes=1)
    meta_path = tmp_path / "intersection-000000" / "scene.json"
    meta = json.loads(meta_path.read_text())
    del meta["generation"]  # as written before scenes carried their parameters
    meta_path.write_text(json.dumps(meta))
    old = {"version": 1, "source": "world", "seed": 0, "cameras": False, "resolution": [352, 128]}
    (tmp_path / "dataset.json").write_text(json.dumps(old))
    with pytest.raises(ValueError, match="--seed 0; this run asks for --seed 7"):
        _record(tmp_path, scenes=2, seed=7)
    assert _record(tmp_path, scenes=2)["recorded"] == ["intersection-000001"]


def test_a_store_of_another_source_is_refused(tmp_path):
    store.write_dataset_meta(tmp_path, {"source": "nuscenes"})
    with pytest.raises(ValueError, match=r"dataset\.json: source: expected world .*got 'nuscenes'"):
        _record(tmp_path)


def test_cli_record_rerun_with_another_seed_exits_2(tmp_path, capsys):
    out = tmp_path / "ds"
    args = ["record", "--family", "highway", "--scenes", "1", "--out", str(out), "--keyframes", "2"]
    assert cli.main(args) == 0
    capsys.readouterr()
    assert cli.main([*args, "--seed", "7"]) == 2
    err = capsys.readouterr().err
    assert "gamead record: error:" in err and "--seed 0" in err and "--seed 7" in err
    assert _dataset_json(out)["seed"] == 0


def test_cli_record_no_depth(tmp_path):
    out = tmp_path / "ds"
    args = ["record", "--family", "merge", "--scenes", "1", "--out", str(out), "--keyframes", "1", "--cameras"]
    assert cli.main([*args, "--resolution", "32", "16", "--no-depth"]) == 0
    [frame, _] = store.read_scene(out, "merge-000000")
    assert frame.cameras.images.shape == (6, 16, 32, 3) and frame.cameras.depth is None
    assert _dataset_json(out)["depth"] is False


# --- stale temporaries of killed writers (item 9) ------------------------------------------------------------------


def _temporaries(root):
    stale, fresh = root / ".tmp-intersection-000001-dead", root / ".tmp-intersection-000002-live"
    for path in (stale, fresh):
        (path / "images").mkdir(parents=True)
        (path / "frames.npz").write_bytes(b"half")
    os.utime(stale, (0, 0))  # a writer killed long ago
    return stale, fresh


def test_record_removes_stale_temporaries_but_not_a_live_writers(tmp_path):
    _record(tmp_path, scenes=1)
    stale, fresh = _temporaries(tmp_path)
    _record(tmp_path, scenes=1)  # nothing to record; the start still cleans up
    assert not stale.exists() and fresh.is_dir()
    shutil.rmtree(fresh)
    assert store.list_scenes(tmp_path) == ["intersection-000000"]


def test_convert_nuscenes_removes_stale_temporaries_first(tmp_path, monkeypatch):
    pytest.importorskip("nuscenes")
    import nuscenes.nuscenes

    from gamead.data import nuscenes as nu

    out = tmp_path / "store"
    out.mkdir()
    stale, fresh = _temporaries(out)

    def stop(*args, **kwargs):
        raise RuntimeError("stop before reading the tables")

    monkeypatch.setattr(nuscenes.nuscenes, "NuScenes", stop)
    with pytest.raises(RuntimeError, match="stop before"):
        nu.convert_nuscenes(tmp_path / "nusc", "v1.0-mini", out, progress=False)
    assert not stale.exists() and fresh.is_dir()
