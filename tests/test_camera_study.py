"""`gamead camera-study`: its configuration, plan and variants, the store check, and a whole tiny study on rendered
cameras that a rerun finds finished."""

from __future__ import annotations

import json

import pytest

from gamead.cli import main
from gamead.study.camera import (
    CAMERA_VARIANTS,
    CameraStudyConfig,
    CameraTask,
    camera_plan,
    camera_variant_config,
    check_camera_store,
)


@pytest.mark.parametrize("changes, message", [
    ({"variants": ("rta", "nope")}, "unknown"),
    ({"variants": ("rta",)}, "compares against 'rta_off'"),
    ({"seeds": (0, 0)}, "distinct training seeds"),
    ({"seeds": ()}, "distinct training seeds"),
    ({"max_range": 0.0}, "--max-range"),
    ({"max_range": float("nan")}, "--max-range"),
    ({"steps": 0}, "camera_study.steps"),
    ({"workers": True}, "camera_study.workers"),
])  # fmt: skip
def test_config_refuses(changes: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        CameraStudyConfig(data="x", **changes)


def test_plan_is_seed_by_seed_reference_first_each_test_after_its_training() -> None:
    cfg = CameraStudyConfig(data="x", variants=("rta_bidir", "rta", "rta_off"), seeds=(3, 1))
    tasks = camera_plan(cfg)
    assert [t.name for t in tasks[:2]] == ["train rta_off-seed3", "test rta_off-seed3"]
    assert [t.seed for t in tasks] == [3] * 6 + [1] * 6
    assert {t.variant for t in tasks} == set(CAMERA_VARIANTS)
    assert all(t.needs == CameraTask("train", t.variant, t.seed).name for t in tasks if t.kind == "test")
    assert all(t.needs is None for t in tasks if t.kind == "train")
    assert len({t.name for t in tasks}) == len(tasks)


def test_variant_configs_are_stage_one_and_differ_only_in_rta() -> None:
    cfg = CameraStudyConfig(data="x", steps=7, batch_size=3)
    off, on, bidir = (camera_variant_config(cfg, v, 5) for v in ("rta_off", "rta", "rta_bidir"))
    assert off.modules.rta is None and on.modules.rta is not None and not on.modules.rta.bidirectional
    assert bidir.modules.rta.bidirectional
    for c in (off, on, bidir):
        assert c.camera.stage == 1 and c.camera.backbone.lr_scale == 0.5
        assert (c.train.steps, c.train.batch_size, c.train.seed) == (7, 3, 5)
    assert on.replace(modules__rta=None) == off
    with pytest.raises(ValueError, match="trains camera presets"):
        camera_variant_config(CameraStudyConfig(data="x", preset="tiny-object"), "rta", 0)


def test_a_store_without_cameras_is_refused(tmp_path, capsys) -> None:
    (tmp_path / "dataset.json").write_text(json.dumps({"cameras": False}))
    with pytest.raises(ValueError, match="does not say the store has cameras"):
        check_camera_store(str(tmp_path))
    assert main(["camera-study", "--data", str(tmp_path), "--out", str(tmp_path / "runs")]) == 2
    assert "--cameras --resolution W H" in capsys.readouterr().err


@pytest.mark.slow
def test_tiny_camera_study_runs_reports_and_resumes(tmp_path, monkeypatch) -> None:
    from gamead.data.record import record_dataset

    monkeypatch.setenv("SDL_VIDEODRIVER", "offscreen")
    data = tmp_path / "world"
    record_dataset("intersection", 3, data, workers=1, seed=0, cameras=True, resolution=(96, 32),
                   world_overrides={"episode_keyframes": 4}, progress=False)  # fmt: skip
    argv = ["camera-study", "--data", str(data), "--out", str(tmp_path / "runs"), "--results", str(tmp_path / "res"),
            "--steps", "2", "--chunk", "1", "--train-per-family", "1", "--val-per-family", "1",
            "--variants", "rta_off", "rta", "--seeds", "0", "--workers", "2"]  # fmt: skip
    assert main(argv) == 0
    report = json.loads((tmp_path / "res" / "camera_study.json").read_text())
    assert report["split"] == {"train": 1, "val": 1, "test": 1}
    run = report["runs"]["rta-seed0"]
    assert [v["step"] for v in run["val_curve"]] == [1, 2] and run["test"]["step"] == 2
    assert 0.0 <= run["test"]["map_mAP"] <= 1.0 and run["val_curve"][0]["loss"] > 0
    row = report["table"]["rta"]
    assert row["map_mAP"]["diff_per_seed"] == [
        pytest.approx(run["test"]["map_mAP"] - report["runs"]["rta_off-seed0"]["test"]["map_mAP"])
    ]
    assert report["samples_per_s"]["median"] > 0
    text = (tmp_path / "res" / "camera_study.md").read_text()
    assert text.startswith("# Camera-mode perception on the world's cameras") and "| rta |" in text
    timings = (tmp_path / "runs" / "timings.jsonl").read_text().splitlines()
    assert main(argv) == 0  # a rerun finds every task finished: no new work is timed
    assert (tmp_path / "runs" / "timings.jsonl").read_text().splitlines() == timings
