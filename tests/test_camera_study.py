"""`gamead camera-study`: its configuration, plan and variants, the store check, and a whole tiny study on rendered
cameras (tests/test_camera_planning.py runs one
through stage 2 and closed loop, and checks the stage-1 report too)."""

from __future__ import annotations

import dataclasses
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
from gamead.study.camera_planning import INIT_JSON, PLANNERS, planner_config, started_from


@pytest.mark.parametrize("changes, message", [
    ({"variants": ("rta", "nope")}, "unknown"),
    ({"variants": ("rta",)}, "compares against 'rta_off'"),
    ({"seeds": (0, 0)}, "distinct training seeds"),
    ({"seeds": ()}, "distinct training seeds"),
    ({"max_range": 0.0}, "--max-range"),
    ({"max_range": float("nan")}, "--max-range"),
    ({"steps": 0}, "camera_study.steps"),
    ({"workers": True}, "camera_study.workers"),
    ({"plan_steps": 5, "variants": ("rta_off",)}, r"--plan-steps: .*\['rta'\]"),
    ({"plan_steps": 5, "families": ("moon",)}, "--families"),
    ({"plan_steps": 5, "families": ()}, "--families"),
    ({"plan_steps": 5, "rescoring": ()}, "--rescoring"),
    ({"plan_steps": 5, "ego": "rocket"}, "--ego"),
    ({"plan_steps": -1}, "camera_study.plan_steps"),
    ({"episodes": -2}, "camera_study.episodes"),
    ({"episode_keyframes": 0}, "--episode-keyframes"),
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


@pytest.mark.parametrize("episodes", [0, 10])
def test_planning_tasks_wait_for_their_stage_one_model(episodes: int) -> None:
    cfg = CameraStudyConfig(data="x", variants=("rta_off", "rta"), seeds=(2,), plan_steps=5, episodes=episodes)
    tasks = {t.name: t for t in camera_plan(cfg)}
    kinds = ("plan_train", "plan_test", "drive") if episodes else ("plan_train", "plan_test")
    assert {t.kind for t in tasks.values()} == {"train", "test", *kinds}
    assert len(tasks) == 4 + len(kinds) * len(PLANNERS)
    assert tasks["plan_train cam_gamead-seed2"].needs == "train rta-seed2"
    assert tasks["plan_train cam_baseline-seed2"].needs == "train rta-seed2"  # the same perception as cam_gamead
    assert tasks["plan_train cam_gamead_norta-seed2"].needs == "train rta_off-seed2"
    assert tasks["plan_train obj_gamead-seed2"].needs is None and tasks["plan_train obj_baseline-seed2"].needs is None
    for t in tasks.values():
        if t.kind in ("plan_test", "drive"):
            assert t.needs == f"plan_train {t.variant}-seed2"
        assert t.needs is None or t.needs in tasks  # nothing waits for a task the plan lacks
    assert "plan_train cam_gamead-seed2" not in {t.name for t in camera_plan(dataclasses.replace(cfg, plan_steps=0))}


def test_planner_configs_pair_camera_with_object_on_the_same_planner() -> None:
    cfg = CameraStudyConfig(data="x", plan_steps=9, batch_size=3)
    cam, cam_base, norta, obj, obj_base = (planner_config(cfg, p, 4) for p in PLANNERS)
    assert cam.mode == cam_base.mode == norta.mode == "camera" and obj.mode == obj_base.mode == "object"
    assert cam.camera.stage == cam_base.camera.stage == 2 and cam.camera.backbone.lr_scale == 0.1
    assert cam.modules.rta is not None and cam.modules.rta == cam_base.modules.rta  # one stage-1 model, RTA on
    assert norta.modules.rta is None and norta.modules.spa == cam.modules.spa  # GameAD's planner, RTA off
    for base in (cam_base, obj_base):
        assert (base.modules.spa, base.modules.mrsa, base.modules.rces) == (None, None, None)
    assert cam.modules.spa is not None and cam.modules.mrsa is not None and cam.modules.rces is not None
    assert cam.planner == obj.planner and cam.modules.mrsa == obj.modules.mrsa  # the same planner in both modes
    for c in (cam, cam_base, norta, obj, obj_base):
        assert (c.train.steps, c.train.batch_size, c.train.seed) == (9, 3, 4)


def test_a_stage_two_whose_stage_one_model_changed_starts_again(tmp_path) -> None:
    """RUN/init.json names the stage-1 checkpoint's content: the same file resumes, a changed one (trained further or
    retrained under the same name) does not; a run without a record yet and an object twin are never stale."""
    init, run = tmp_path / "stage1.pt", tmp_path / "run"
    run.mkdir()
    init.write_bytes(b"stage-1 weights")
    record, stale = started_from(run, init)
    assert record["init"] == str(init) and len(record["sha256"]) == 64 and not stale
    (run / INIT_JSON).write_text(json.dumps(record))
    assert started_from(run, init) == (record, False)
    init.write_bytes(b"stage-1 weights, 500 steps further")
    new, stale = started_from(run, init)
    assert stale and new["sha256"] != record["sha256"]
    assert started_from(run, None) == (None, False)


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


def test_models_are_configured_at_the_stores_image_size(tmp_path) -> None:
    (tmp_path / "dataset.json").write_text(json.dumps({"cameras": True, "resolution": [176, 64]}))
    cfg = CameraStudyConfig(data=str(tmp_path), plan_steps=5)
    stage1 = camera_variant_config(cfg, "rta", 0)
    stage2 = planner_config(cfg, "cam_gamead", 0)
    for c in (stage1, stage2):  # what the closed loop renders and `gamead export` traces at
        assert (c.camera.image_width, c.camera.image_height) == (176, 64)
    default = camera_variant_config(CameraStudyConfig(data=str(tmp_path / "none")), "rta", 0)
    assert (default.camera.image_width, default.camera.image_height) == (352, 128)  # no dataset.json: the preset's


def test_a_store_without_cameras_is_refused(tmp_path, capsys) -> None:
    (tmp_path / "dataset.json").write_text(json.dumps({"cameras": False}))
    with pytest.raises(ValueError, match="does not say the store has cameras"):
        check_camera_store(str(tmp_path))
    assert main(["camera-study", "--data", str(tmp_path), "--out", str(tmp_path / "runs")]) == 2
    assert "--cameras --resolution W H" in capsys.readouterr().err


def test_a_rerun_with_other_options_over_trained_models_is_refused(tmp_path, capsys) -> None:
    from gamead.errors import RunMismatch
    from gamead.study.camera import check_camera_models
    from gamead.study.camera_base import camera_run_dir

    (tmp_path / "dataset.json").write_text(json.dumps({"cameras": True, "resolution": [176, 64]}))
    first = CameraStudyConfig(data=str(tmp_path), out=str(tmp_path / "runs"), steps=7, variants=("rta_off",))
    run = camera_run_dir(first, "rta_off", 0)
    run.mkdir(parents=True)
    (run / "config.json").write_text(camera_variant_config(first, "rta_off", 0).to_json())
    check_camera_models(first)  # the same options: the models are this study's
    for changes, field in (({"steps": 9}, "train.steps"), ({"batch_size": 4}, "train.batch_size"),
                           ({"preset": "small-camera"}, "camera.")):  # fmt: skip
        with pytest.raises(RunMismatch, match=rf"rta_off-seed0 was trained with another config .*{field}"):
            check_camera_models(dataclasses.replace(first, **changes))
    args = ["camera-study", "--data", str(tmp_path), "--out", str(tmp_path / "runs"), "--steps", "9",
            "--variants", "rta_off", "--seeds", "0", "--results", str(tmp_path / "res"), "--report-only"]  # fmt: skip
    assert main(args) == 2
    assert "differs in: train.steps" in capsys.readouterr().err and not (tmp_path / "res").exists()
