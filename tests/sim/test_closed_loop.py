"""Closed-loop runs: JSONL streaming and resume, failed episodes, shards, both egos, and derived world facts."""

from __future__ import annotations

import dataclasses
import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from gamead import geometry
from gamead.sim import closed_loop as cl
from gamead.sim.planners import ConstantVelocityPlanner, IDMPlanner
from gamead.types import AGENT_CLASSES, PLAN_STEPS
from gamead.world.families import family_config
from gamead.world.idm import IDMParams, acceleration
from gamead.world.world import World

FAMILY = "merge"  # the cheapest family to reset and step
SHORT = {"episode_keyframes": 3}


class CountingPlanner(ConstantVelocityPlanner):
    """Constant velocity; counts the episodes it was reset for, can raise on chosen seeds."""

    def __init__(self, fail_on=(), interrupt_on=()):
        self.seeds, self.fail_on, self.interrupt_on = [], set(fail_on), set(interrupt_on)

    def reset(self, seed):
        if seed in self.interrupt_on:
            raise KeyboardInterrupt  # stands in for the run being killed
        self.seeds.append(seed)
        self.current = seed

    def plan(self, frame):
        if self.current in self.fail_on:
            raise RuntimeError("simulated simulator failure")
        return super().plan(frame)


def _cfg(tmp_path, **kw):
    return cl.ClosedLoopConfig(
        **{"planner": "cv", "family": FAMILY, "out": str(tmp_path), "episodes": 4, "seed": 10,
           "world_overrides": SHORT, **kw}
    )  # fmt: skip


def _lines(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_resume_after_kill_runs_only_the_rest(tmp_path):
    cfg = _cfg(tmp_path)
    first = CountingPlanner(interrupt_on={12})
    with pytest.raises(KeyboardInterrupt):
        cl.run_closed_loop(cfg, progress=False, factory=lambda world: first)
    assert [e["seed"] for e in _lines(cfg.episode_file)] == [10, 11]
    second = CountingPlanner()
    summary = cl.run_closed_loop(cfg, progress=False, factory=lambda world: second)
    assert second.seeds == [12, 13]
    assert [e["seed"] for e in _lines(cfg.episode_file)] == [10, 11, 12, 13]
    assert summary["episodes"] == 4 and summary["failed"] == 0
    third = CountingPlanner()
    cl.run_closed_loop(cfg, progress=False, factory=lambda world: third)
    assert third.seeds == []  # everything finished: nothing re-runs
    assert json.loads(cfg.summary_file.read_text())["episodes"] == 4


def test_failed_episode_is_recorded_and_the_run_goes_on(tmp_path):
    cfg = _cfg(tmp_path, episodes=3)
    planner = CountingPlanner(fail_on={11})
    summary = cl.run_closed_loop(cfg, progress=False, factory=lambda world: planner)
    lines = _lines(cfg.episode_file)
    assert [e["status"] for e in lines] == ["ok", "failed", "ok"]
    assert "simulated simulator failure" in lines[1]["error"] and lines[1]["where"].startswith("test_closed_loop.py")
    assert summary["episodes"] == 3 and summary["failed"] == 1
    assert summary["failures"] == [{"seed": 11, "error": "RuntimeError: simulated simulator failure", "attempts": 1}]


def test_torn_last_line_is_dropped(tmp_path):
    path = tmp_path / "episodes.jsonl"
    cl.append_episode(path, {"seed": 1, "status": "ok", "x": float("nan")})
    with open(path, "a") as handle:
        handle.write('{"seed": 2, "sta')  # killed mid-write
    assert cl.read_episodes(path) == [{"seed": 1, "status": "ok", "x": None}]
    cl.append_episode(path, {"seed": 3, "status": "ok"})
    assert [e["seed"] for e in cl.read_episodes(path)] == [1, 3]


def test_shards_split_the_seeds_and_the_summary_joins_them(tmp_path):
    seen = []
    for i in range(2):
        planner = CountingPlanner()
        cl.run_closed_loop(_cfg(tmp_path, shard=(i, 2)), progress=False, factory=lambda world, p=planner: p)
        seen.append(planner.seeds)
    assert seen == [[10, 12], [11, 13]]
    summary = json.loads(_cfg(tmp_path).summary_file.read_text())
    assert summary["episodes"] == 4
    assert cl.parse_shard("1/3") == (1, 3)
    for bad in ("3/3", "x", "1/0"):
        with pytest.raises(ValueError, match="shard"):
            cl.parse_shard(bad)


def test_two_episode_smoke_with_both_egos_and_builtin_planners(tmp_path):
    for planner, ego in (("cv", "pid"), ("idm", "exact")):
        cfg = _cfg(tmp_path, planner=planner, ego=ego, episodes=2, world_overrides={"episode_keyframes": 4})
        summary = cl.run_closed_loop(cfg, progress=False)
        lines = _lines(cfg.episode_file)
        assert [e["status"] for e in lines] == ["ok", "ok"], lines
        for e in lines:
            assert 0.0 <= e["route_completion"] <= 100.0 and 0.0 <= e["driving_score"] <= e["route_completion"]
            assert e["keyframes"] <= 5 and e["ego"] == ego
            assert e["min_ttc"] is None or 0.0 <= e["min_ttc"] <= geometry.TTC_MAX
        assert summary["episodes"] == 2 and summary["ego"] == ego
        assert cfg.summary_file.name == f"closed_loop_{planner}_{FAMILY}{'' if ego == 'exact' else '_pid'}.json"
        assert "DS" in cl.summaries_table([summary])


def test_world_egos_record_sim_states_and_pid_follows_a_straight_plan():
    for ego in ("exact", "pid"):
        world = World(family_config(FAMILY, **SHORT), cl.ego_follower(ego))
        frame = world.reset(3)
        speed = float(np.linalg.norm(frame.ego_status[6:8]))
        plan = ConstantVelocityPlanner().plan(frame)
        pose0 = world.ego_pose()
        world.step(plan)
        assert len(world.sim_states) == 1 + world.config.substeps
        moved = geometry.to_frame(world.ego_pose()[:2], pose0)
        assert moved[0] == pytest.approx(speed * 0.5, rel=0.05) and abs(moved[1]) < 0.05
        np.testing.assert_allclose(world.sim_states[-1][:3], world.ego_pose(), atol=1e-9)
        world.reset(4)
        assert len(world.sim_states) == 1


def test_idm_acceleration_known_values():
    cfg = IDMParams()
    assert acceleration(0.0, 10.0, math.inf, 0.0, cfg) == pytest.approx(3.0)
    assert acceleration(10.0, 10.0, math.inf, 0.0, cfg) == pytest.approx(0.0)
    # 10 m/s behind a standing car 20 m ahead: s* = 5 + 15 + 100 / (2 sqrt(15))
    wanted = 5.0 + 15.0 + 100.0 / (2 * math.sqrt(15.0))
    assert acceleration(10.0, 10.0, 20.0, 0.0, cfg) == pytest.approx(3.0 * (0.0 - (wanted / 20.0) ** 2))
    # a leader far faster than the ego: s* never drops below s0
    assert acceleration(0.0, 10.0, 2.5, 30.0, cfg) == pytest.approx(3.0 * (1.0 - (5.0 / 2.5) ** 2))


def test_idm_planner_stops_behind_a_standing_leader():
    world = World(family_config("highway", episode_keyframes=2))
    frame = world.reset(0)
    planner = IDMPlanner(world)
    free = planner.plan(frame)
    assert free.shape == (PLAN_STEPS, 2) and np.all(np.diff(free[:, 0]) > 0)
    leader_xy = free[-1].copy()  # a car standing on the route where the free plan ends (3 s ahead)
    frame.agent_boxes = np.array([[*leader_xy, 0.75, 4.5, 1.8, 1.5, 0.0]])
    frame.agent_velocity = np.zeros((1, 2))
    blocked = planner.plan(frame)
    assert np.linalg.norm(blocked[-1]) < np.linalg.norm(free[-1])
    assert np.linalg.norm(blocked[-1]) < np.linalg.norm(leader_xy) - 4.5  # stops short of its rear bumper


def test_collision_class_from_the_new_crashed_partner():
    ego = SimpleNamespace(position=np.zeros(2))
    old = SimpleNamespace(position=np.array([1.0, 0.0]), crashed=True, agent_class=AGENT_CLASSES.index("car"))
    new = SimpleNamespace(position=np.array([3.0, 0.0]), crashed=True, agent_class=AGENT_CLASSES.index("barrier"))
    world = SimpleNamespace(ego=ego, road=SimpleNamespace(vehicles=[ego, old], objects=[new]))
    before = {id(old): True, id(new): False}
    assert cl.collision_class(world, before) == "static"  # the already-crashed car is not the partner
    assert cl.collision_class(world, {}) == "vehicle"  # both new: the nearest one


def test_a_crashed_truck_running_into_the_ego_is_the_partner_not_the_nearest_pedestrian():
    # city seed 20085: two trucks crashed into each other, one slid into the standing ego beside a waiting crosser
    ego = SimpleNamespace(position=np.zeros(2))
    ped = AGENT_CLASSES.index("pedestrian")
    walker = SimpleNamespace(position=np.array([1.5, 3.3]), crashed=False, agent_class=ped)
    truck = SimpleNamespace(position=np.array([-4.8, -1.4]), crashed=True, agent_class=None)
    world = SimpleNamespace(ego=ego, road=SimpleNamespace(vehicles=[ego, truck], objects=[walker]))
    assert cl.collision_class(world, {id(truck): True, id(walker): False}) == "vehicle"


def _tiny_checkpoint(tmp_path) -> None:
    """An untrained tiny-object checkpoint at tmp_path/tiny.pt."""
    import torch

    from gamead.config import tiny_object
    from gamead.io import save_torch
    from gamead.model import build_model

    torch.manual_seed(0)
    cfg = tiny_object()
    save_torch({"model": build_model(cfg).state_dict(), "config": cfg.to_dict(), "step": 0}, tmp_path / "tiny.pt")


def test_checkpoint_planner_drives_with_memory(tmp_path):
    _tiny_checkpoint(tmp_path)
    run = _cfg(tmp_path, planner=str(tmp_path / "tiny.pt"), episodes=2)
    summary = cl.run_closed_loop(run, progress=False)
    lines = _lines(run.episode_file)
    assert run.episode_file.name == f"episodes_tiny_{FAMILY}.jsonl"
    assert [e["status"] for e in lines] == ["ok", "ok"], lines
    assert summary["episodes"] == 2
    assert all(0.0 <= e["rescore_flags"] <= 100.0 for e in lines)  # the decision trace of a checkpoint planner
    assert summary["scores"]["rescore_flags"]["n"] == 2
    from gamead.sim.planners import planner_factory

    world = World(family_config(FAMILY, **SHORT))
    planner = planner_factory(str(tmp_path / "tiny.pt"))(world)
    frame = world.reset(0)
    plan = planner.plan(frame)
    assert plan.shape == (PLAN_STEPS, 2) and np.isfinite(plan).all()
    assert planner.memory is not None and not planner.first
    assert planner.decisions.keyframes == 1
    planner.reset(1)
    assert planner.memory is None and planner.first and planner.decisions.keyframes == 0
    with pytest.raises(FileNotFoundError, match=r"nope\.pt"):
        planner_factory(str(tmp_path / "nope.pt"))


def test_rescoring_off_is_another_run_with_its_own_files(tmp_path):
    """`rescore=False` names its own files and run key, and reaches the loaded model."""
    from gamead.sim.planners import planner_factory

    _tiny_checkpoint(tmp_path)
    on = _cfg(tmp_path, planner=str(tmp_path / "tiny.pt"), episodes=1)
    off = dataclasses.replace(on, rescore=False)
    assert off.episode_file.name == f"episodes_tiny_norescore_{FAMILY}.jsonl" != on.episode_file.name
    assert cl.run_key(cl.run_identity(on)) != cl.run_key(cl.run_identity(off))
    assert "rescore" not in cl.run_identity(on)["planner"]  # older run keys stay valid
    cl.run_closed_loop(off, progress=False)
    assert [e["status"] for e in _lines(off.episode_file)] == ["ok"] and not on.episode_file.exists()
    world = World(family_config(FAMILY, **SHORT))
    assert planner_factory(str(tmp_path / "tiny.pt"), rescore=False)(world).model.planner.cfg.rescore is False
    assert planner_factory(str(tmp_path / "tiny.pt"))(world).model.planner.cfg.rescore is True
    # a builtin planner has no rescoring: the flag leaves its files alone
    assert dataclasses.replace(_cfg(tmp_path, planner="cv"), rescore=False).stem == f"cv_{FAMILY}"


@pytest.mark.parametrize(
    ("field", "value", "suffix", "default", "bad", "flag"),
    [
        ("risk_select", 3.0, "rs3", 0.0, -1.0, "--risk-select"),  # issue 12: the risk-aware mode choice
        ("rescore_confidence", 0.125, "conf0.125", 0.5, 1.5, "--rescore-confidence"),  # a threshold chosen on val
    ],
)
def test_a_postprocessing_override_is_another_run_with_its_own_files(tmp_path, field, value, suffix, default, bad,
                                                                     flag):  # fmt: skip
    """`risk_select` and `rescore_confidence` each name their own files and run key and reach the model; unset, the
    identity is the old one, and a builtin planner's file name ignores them."""
    from gamead.sim.planners import planner_factory

    _tiny_checkpoint(tmp_path)
    plain = _cfg(tmp_path, planner=str(tmp_path / "tiny.pt"), episodes=1)
    changed = dataclasses.replace(plain, **{field: value})
    assert changed.episode_file.name == f"episodes_tiny_{suffix}_{FAMILY}.jsonl" != plain.episode_file.name
    assert field not in cl.run_identity(plain)["planner"]
    assert cl.run_identity(changed)["planner"][field] == value
    assert cl.run_key(cl.run_identity(plain)) != cl.run_key(cl.run_identity(changed))
    world = World(family_config(FAMILY, **SHORT))
    assert (
        getattr(planner_factory(str(tmp_path / "tiny.pt"), **{field: value})(world).model.planner.cfg, field) == value
    )
    assert getattr(planner_factory(str(tmp_path / "tiny.pt"))(world).model.planner.cfg, field) == default
    assert dataclasses.replace(_cfg(tmp_path, planner="cv"), **{field: value}).stem == f"cv_{FAMILY}"
    with pytest.raises(ValueError, match=flag):
        dataclasses.replace(plain, **{field: bad})


def test_the_run_key_follows_the_driving_code(tmp_path):
    """Episodes of changed world/model/closed-loop code are another run: the fingerprint covers their sources only."""
    for name in ("world/a.py", "sim/b.py", "model.py", "demo.py"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text("x = 1\n")
    first = cl.code_fingerprint(str(tmp_path))
    (tmp_path / "demo.py").write_text("x = 2\n")  # not driving code
    cl.code_fingerprint.cache_clear()
    assert cl.code_fingerprint(str(tmp_path)) == first
    (tmp_path / "world" / "a.py").write_text("x = 2\n")
    cl.code_fingerprint.cache_clear()
    assert cl.code_fingerprint(str(tmp_path)) != first
    assert cl.run_identity(_cfg(tmp_path, planner="cv"))["code"] == cl.code_fingerprint()  # this package's own


def test_the_decision_trace_counts_flagged_keyframes_and_flips_under_one_command():
    from gamead.planning.plan_selection import COLLISION_PENALTY
    from gamead.sim.planners import DecisionTrace

    trace = DecisionTrace()
    flagged, clean = np.array([COLLISION_PENALTY, 0.3, 0.1]), np.array([0.2, 0.3, 0.1])
    for scores, chosen, command in ((flagged, 1, 2), (clean, 1, 2), (flagged, 2, 2), (clean, 0, 1), (clean, 0, 1)):
        trace.add(scores, chosen, command)
    # 2 of 5 keyframes flagged; pairs under one command: (1->1), (1->2), (0->0) -> one flip in three
    assert trace.scores() == {"rescore_flags": 40.0, "mode_flips": pytest.approx(100.0 / 3)}
    assert DecisionTrace().scores() == {"rescore_flags": None, "mode_flips": None}
