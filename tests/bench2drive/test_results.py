"""Bench2Drive's own files and scores: the leaderboard's results JSON, metric_info.json and what Bench2Drive's tools
compute from them, on hand-made files whose numbers are worked out here, and on real closed-loop and bridge runs."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from gamead import cli
from gamead.bench2drive import results
from gamead.metrics.closed_loop import driving_score
from gamead.sim import closed_loop as cl


def _record(route: int, family: str, status: str, composed: float, **infractions: list[str]) -> dict:
    lists = {key: list(infractions.get(key, [])) for key in results.INFRACTION_KEYS}
    return {"index": route, "route_id": results.route_id(route), "scenario_name": family,
            "save_name": results.save_name(route, family), "status": status, "infractions": lists,
            "scores": {"score_composed": composed, "score_route": 100.0,
                       "score_penalty": composed / 100.0}}  # fmt: skip


def _steps(count: int, brake: range = range(0)) -> dict[str, dict]:
    """metric_info steps of a car heading +x at 10 m/s, braking at -6 m/s^2 in the `brake` ticks."""
    steps = {}
    for t in range(count):
        a = -6.0 if t in brake else 0.0
        steps[str(t)] = {"acceleration": [a, 0.0, 0.0], "angular_velocity": [0.0, 0.0, 0.0],
                         "forward_vector": [1.0, 0.0, 0.0], "right_vector": [0.0, 1.0, 0.0],
                         "location": [0.5 * t, 0.0, 0.0], "rotation": [0.0, 0.0, 0.0]}  # fmt: skip
    return steps


def test_scores_of_hand_made_files(tmp_path, capsys) -> None:
    speed = "Average speed is {}% of the surrounding traffic's one"
    records = [
        _record(0, "merge", "Perfect", 100.0),  # a success
        _record(1, "highway", "Completed", 100.0, min_speed_infractions=[speed.format(80), speed.format("120.0")]),
        _record(2, "city", "Failed - Agent timed out", 35.0, route_timeout=["Route timeout."],
                scenario_timeouts=["Agent timed out a scenario"], min_speed_infractions=[speed.format(2000)]),
        _record(3, "intersection", "Completed", 60.0, collisions_vehicle=["Agent collided"],
                min_speed_infractions=[speed.format(50)]),
    ]  # fmt: skip
    (tmp_path / "part.json").write_text(json.dumps({"_checkpoint": {"records": records[:3]}}))
    (tmp_path / "rest.json").write_text(json.dumps({"_checkpoint": {"records": records[3:]}}))
    (tmp_path / "merged.json").write_text("{}")  # merge_route_json.py's own output is not read
    for route, brake in ((0, range(0)), (1, range(25, 36))):
        folder = tmp_path / records[route]["save_name"]
        folder.mkdir()
        (folder / "metric_info.json").write_text(json.dumps(_steps(40, brake)))
    got = results.scores(tmp_path)
    assert got["routes"] == 4
    assert got["driving_score"] == pytest.approx((100 + 100 + 35 + 60) / 4)  # 73.75
    assert got["success_rate"] == pytest.approx(2 / 4)  # the Perfect one, and the Completed one with min speed only
    assert got["efficiency"] == pytest.approx((100 + 50) / 2)  # route 1: mean(80, 120); 2000 % is dropped; route 3
    assert got["smoothness"] == pytest.approx((1.0 + 0.5) / 2) and got["smoothness_routes"] == 2  # the brake's chunk
    assert got["abilities"] == {"Merging": 0.5, "Overtaking": 1.0, "Emergency_Brake": 0.0, "Give_Way": None,
                                "Traffic_Signs": None}  # fmt: skip
    assert got["ability_mean"] == pytest.approx(0.5)
    assert cli.main(["bench2drive-scores", str(tmp_path), "--json", str(tmp_path / "scores.out")]) == 0
    out = capsys.readouterr().out
    assert "| 4 | 73.75 | 50.00 | 75.00 | 75.00 |" in out
    assert json.loads((tmp_path / "scores.out").read_text())["routes"] == 4


def test_smoothness_follows_the_tools_rules() -> None:
    calm = list(_steps(45).values())
    assert results.route_smoothness(calm) == 1.0  # two full chunks, the last 5 ticks dropped
    assert results.route_smoothness(list(_steps(45, range(41, 45)).values())) == 1.0  # the brake is in the dropped tail
    assert results.route_smoothness(list(_steps(10, range(3, 8)).values())) == 0.0  # short: tested whole
    turning = [dict(s, angular_velocity=[0.0, 0.0, 1.2]) for s in calm]  # 1.2 deg/s, compared as rad/s (> 0.95)
    assert results.route_smoothness(turning) == 0.0
    assert results.route_smoothness([dict(s, angular_velocity=[0.0, 0.0, 0.5]) for s in calm]) == 1.0


def test_refusals_name_the_file(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="no such folder"):
        results.scores(tmp_path / "none")
    with pytest.raises(ValueError, match="no results JSON with route records"):
        results.scores(tmp_path)
    (tmp_path / "bad.json").write_text('{"values": []}')
    with pytest.raises(ValueError, match=r"bad\.json: not a leaderboard results file"):
        results.scores(tmp_path)
    assert cli.main(["bench2drive-scores", str(tmp_path)]) == 2


@pytest.mark.parametrize(
    "episode",
    [
        {"route_completion": 100.0, "collided_with": None, "timeout": 0.0, "off_road_pct": 0.0, "success": 1.0},
        {"route_completion": 100.0, "collided_with": None, "timeout": 0.0, "off_road_pct": 12.5, "success": 0.0},
        {"route_completion": 40.0, "collided_with": "pedestrian", "timeout": 0.0, "off_road_pct": 0.0, "success": 0.0},
        {"route_completion": 70.0, "collided_with": "static", "timeout": 0.0, "off_road_pct": 3.0, "success": 0.0},
        {"route_completion": 55.0, "collided_with": None, "timeout": 1.0, "off_road_pct": 0.0, "success": 0.0},
        {"route_completion": 100.0, "collided_with": "vehicle", "timeout": 0.0, "off_road_pct": 0.0, "success": 0.0},
    ],
)
def test_a_route_record_scores_like_our_driving_score(episode: dict) -> None:
    episode = {**episode, "seed": 4, "family": "merge", "collision": float(episode["collided_with"] is not None),
               "route_length": 200.0, "efficiency": 90.0, "status": "ok"}  # fmt: skip
    record = results.route_record(episode, 0)
    ours = driving_score(episode["route_completion"], episode["collided_with"], bool(episode["timeout"]),
                         episode["off_road_pct"])  # fmt: skip
    assert record["scores"]["score_composed"] == pytest.approx(ours, abs=1e-5)
    assert results.successful(record) == bool(episode["success"])
    assert record["num_infractions"] == sum(len(v) for v in record["infractions"].values())
    if episode["timeout"]:
        assert record["status"] == "Failed - Agent timed out" and record["infractions"]["route_timeout"]
    if episode["off_road_pct"]:
        metres = 200.0 * episode["route_completion"] / 100 * episode["off_road_pct"] / 100
        assert (
            f"about {metres:.3f} meters ({episode['off_road_pct']:.2f}% of the completed route)"
            in (record["infractions"]["outside_route_lanes"][0])
        )
        total = results.results_json([record])["_checkpoint"]["global_record"]["infractions"]["outside_route_lanes"]
        assert total == pytest.approx(round(metres / 1000, 3))  # the leaderboard's total km off the route lanes
    failed = results.route_record({**episode, "status": "failed"}, 1)
    assert failed["status"] == "Failed - Agent crashed" and failed["scores"]["score_composed"] == 0.0


def test_a_closed_loop_run_in_the_leaderboards_files_gives_its_summary(tmp_path) -> None:
    cfg = cl.ClosedLoopConfig(planner="cv", family="merge", out=str(tmp_path), episodes=4,
                              world_overrides={"episode_keyframes": 10})  # fmt: skip
    summary = cl.run_closed_loop(cfg, progress=False)
    episodes = cl.read_episodes(cfg.episode_file)
    data = results.write_results(episodes, tmp_path / "b2d" / results.RESULTS_JSON)
    assert [r["route_id"] for r in data["_checkpoint"]["records"]] == [f"RouteScenario_{s}_rep0" for s in range(4)]
    assert data["_checkpoint"]["progress"] == [4, 4] and data["labels"][0] == "Avg. driving score"
    assert len(data["values"]) == len(data["labels"]) == 15 and data["entry_status"] == "Finished"
    assert all(r["meta"]["route_length"] > 0 for r in data["_checkpoint"]["records"])
    got = results.scores(tmp_path / "b2d")
    assert got["driving_score"] == pytest.approx(summary["scores"]["driving_score"]["mean"], abs=1e-5)
    assert 100 * got["success_rate"] == pytest.approx(summary["scores"]["success"]["mean"])
    assert got["efficiency"] == pytest.approx(summary["scores"]["efficiency"]["mean"], abs=0.01)
    mean = data["_checkpoint"]["global_record"]["scores_mean"]["score_composed"]
    assert mean == pytest.approx(got["driving_score"], abs=1e-5)


def test_metric_info_is_carlas_frame() -> None:
    dt = 0.05
    north = results.metric_info_step(np.array([3.0, 4.0, math.pi / 2, 10.0]), np.array([3.0, 3.5, math.pi / 2, 9.0]),
                                     dt)  # fmt: skip
    assert north["location"] == [3.0, -4.0, 0.0]  # CARLA's y is our -y
    assert north["rotation"][2] == pytest.approx(-90.0)  # yaw clockwise from above
    np.testing.assert_allclose(north["forward_vector"], [0.0, -1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(north["right_vector"], [1.0, 0.0, 0.0], atol=1e-12)  # right of north is east
    np.testing.assert_allclose(north["acceleration"], [0.0, -20.0, 0.0], atol=1e-9)  # +1 m/s in 0.05 s, forward
    turning = results.metric_info_step(np.array([0.0, 0.0, 0.05, 10.0]), np.array([0.0, 0.0, 0.0, 10.0]), dt)
    assert turning["angular_velocity"][2] == pytest.approx(-math.degrees(1.0))  # a left turn at 1 rad/s
    lateral = np.dot(turning["acceleration"][:2], turning["right_vector"][:2])
    assert lateral == pytest.approx(-10.0)  # v x yaw rate to the left: negative along CARLA's right vector


def test_a_bridge_run_writes_the_leaderboards_files(tmp_path) -> None:
    import torch

    from tests.sim.test_closed_loop_camera import FAMILY, _checkpoint

    torch.set_num_threads(1)
    path = _checkpoint(tmp_path)
    out = tmp_path / "b2d"
    args = ["closed-loop", "--planner", path, "--family", FAMILY, "--episodes", "2", "--episode-keyframes", "2",
            "--out", str(out), "--through", "bench2drive"]  # fmt: skip
    assert cli.main(args) == 0
    folder = out / f"b2d_stage2_{FAMILY}_bench2drive"
    data = json.loads((folder / results.RESULTS_JSON).read_text())
    records = data["_checkpoint"]["records"]
    assert [r["save_name"] for r in records] == [results.save_name(s, FAMILY) for s in (0, 1)]
    for record in records:
        steps = json.loads((folder / record["save_name"] / results.METRIC_INFO_JSON).read_text())
        assert list(steps) == [str(t) for t in range(len(steps))] and len(steps) >= 20  # every 20 Hz tick
        assert set(steps["0"]) == {"acceleration", "angular_velocity", "forward_vector", "right_vector", "location",
                                   "rotation"}  # fmt: skip
    summary = json.loads((out / f"closed_loop_stage2_{FAMILY}_bench2drive.json").read_text())
    got = results.scores(folder)
    assert got["driving_score"] == pytest.approx(summary["scores"]["driving_score"]["mean"], abs=1e-5)
    assert 100 * got["success_rate"] == pytest.approx(summary["scores"]["success"]["mean"])
    assert got["smoothness_routes"] == 2
