"""`gamead camera-study --plan-steps`: a whole tiny study (stage 1 with RTA off and on, its report, stage 2, the
object twins, open loop and closed loop from rendered cameras) and a rerun that finds it finished
(gamead/study/camera.py, gamead/study/camera_planning.py). One study checks both stages: each costs ~40 s of a core."""

from __future__ import annotations

import json

import pytest

from gamead.cli import main
from gamead.data.record import record_dataset
from gamead.study.camera_base import RESCORING
from gamead.study.camera_planning import PAIRS, PLANNERS


@pytest.mark.slow
def test_tiny_camera_study_runs_both_stages_reports_and_resumes(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("SDL_VIDEODRIVER", "offscreen")
    # 3 intersection scenes (1 train, 1 validation, 1 test) of 8 keyframes, two frames each with the 3 s future the
    # L2 needs, 96 x 32 cameras; RTA off and on, one seed, two workers
    data = tmp_path / "world"
    record_dataset("intersection", 3, data, workers=1, seed=0, cameras=True, resolution=(96, 32),
                   world_overrides={"episode_keyframes": 8}, progress=False)  # fmt: skip
    argv = ["camera-study", "--data", str(data), "--out", str(tmp_path / "runs"), "--results", str(tmp_path / "res"),
            "--chunk", "1", "--train-per-family", "1", "--val-per-family", "1", "--variants", "rta_off", "rta",
            "--seeds", "0", "--workers", "2", "--steps", "2", "--plan-steps", "1", "--families", "intersection",
            "--episodes", "1", "--episode-keyframes", "3", "--rescoring", "on", "off", "val"]  # fmt: skip
    assert main(argv) == 0
    report = json.loads((tmp_path / "res" / "camera_study.json").read_text())
    assert report["split"] == {"train": 1, "val": 1, "test": 1}
    run = report["runs"]["rta-seed0"]
    assert [v["step"] for v in run["val_curve"]] == [1, 2] and run["test"]["step"] == 2
    assert 0.0 <= run["test"]["map_mAP"] <= 1.0 and run["val_curve"][0]["loss"] > 0
    assert report["table"]["rta"]["map_mAP"]["diff_per_seed"] == [
        pytest.approx(run["test"]["map_mAP"] - report["runs"]["rta_off-seed0"]["test"]["map_mAP"])
    ]
    assert report["samples_per_s"]["median"] > 0
    tasks = [json.loads(line)["task"] for line in (tmp_path / "runs" / "timings.jsonl").read_text().splitlines()]
    assert {f"{k} {p}-seed0" for p in PLANNERS for k in ("plan_train", "plan_test", "drive")} <= set(tasks)
    # a camera planner trains after its stage-1 model (stage 2 starts from it)
    assert tasks.index("plan_train cam_gamead-seed0") > tasks.index("train rta-seed0")
    assert tasks.index("plan_train cam_baseline-seed0") > tasks.index("train rta-seed0")
    assert tasks.index("plan_train cam_gamead_norta-seed0") > tasks.index("train rta_off-seed0")
    planning = report["planning"]
    for name, row in planning["rows"].items():
        assert row["L2_avg"] > 0 and set(row["drive"]) == set(RESCORING.values()), name
        for setting, drive in row["drive"].items():
            assert drive["episodes"] == 1 and drive["ms_per_keyframe"] > 0, (name, setting)
            assert 0.0 <= drive["rescore_flags"] <= 100.0, name  # every planner here is a checkpoint: it traces
        assert row["drive"]["rescore off"]["rescore_flags"] == 0.0  # rescoring off penalises nothing
    rows = planning["rows"]
    assert rows["cam_gamead"]["L2_over_object"] == pytest.approx(rows["cam_gamead"]["L2_avg"] /
                                                                 rows["obj_gamead"]["L2_avg"])  # fmt: skip
    drive = json.loads((tmp_path / "res" / "camera_drive.json").read_text())
    assert {(c["name"], c["rescore"]) for c in drive} == {(n, r) for n, _, _ in PAIRS for r in RESCORING}
    # every planner was calibrated on the validation scene, and its "val" episodes drive at that threshold
    calibration = {(r["planner"], r["seed"]): r for r in planning["calibration"]}
    assert set(calibration) == {(p, 0) for p in PLANNERS}
    for (planner, _), r in calibration.items():
        assert r["own_threshold"] == 0.5 and r["targets"] > 0, planner
        if r["threshold"] is not None:
            assert 0.0 <= r["threshold"] <= 1.0 and 0.0 < r["f1"] <= 1.0, planner
            pattern = f"episodes_{planner}-seed0_conf*_intersection*.jsonl"
            files = list((tmp_path / "runs" / "closed_loop").glob(pattern))
            assert len(files) == 1, (planner, files)
    assert all(c["pairs"] == 1 and c["family"] == "intersection" and len(c["mcnemar"]) == 3 for c in drive)
    assert {"delta_col", "ci", "delta_ds", "delta_rc"} <= set(drive[0])
    text = (tmp_path / "res" / "camera_study.md").read_text()
    assert text.startswith("# Camera-mode perception on the world's cameras") and "| rta |" in text
    assert "| rescore flag % | mode flip % |" in text
    assert "## Closed loop from images: intersection" in text
    assert "| camera GameAD − camera baseline | intersection | rescore on | 1 |" in text
    assert (tmp_path / "res" / "camera_drive.md").read_text().startswith("# Driving from images")
    done = (tmp_path / "runs" / "timings.jsonl").read_text().splitlines()
    assert main(argv) == 0  # a rerun finds every task finished: no new work is timed
    assert (tmp_path / "runs" / "timings.jsonl").read_text().splitlines() == done
