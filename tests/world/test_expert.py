"""Tests of the look-ahead expert: trajectory pieces, collision scoring, branch and bound, short episodes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gamead.types import PLAN_STEPS
from gamead.world import expert as E
from gamead.world import expert_geometry, families, highway
from gamead.world import world as W

CFG = E.ExpertConfig()


def test_lateral_profile_endpoints_and_monotone():
    ds = np.linspace(0.0, 100.0, 201)
    lateral = expert_geometry.lateral_profile(ds, 4.0, 0.0, 20.0, CFG)
    assert lateral[0] == pytest.approx(4.0)
    assert np.all(lateral[ds >= 60.0] == 0.0)  # blend = 20 m/s x 3 s
    assert np.all(np.diff(lateral) <= 1e-12)


def test_lateral_profile_continues_an_ongoing_change():
    """Re-planned mid-change (offset 2 m, already moving towards the lane), the offset shrinks at once."""
    ds = np.array([0.0, 1.0])
    restarted = expert_geometry.lateral_profile(ds, 2.0, 0.0, 20.0, CFG)
    continued = expert_geometry.lateral_profile(ds, 2.0, -0.1, 20.0, CFG)
    assert continued[1] < restarted[1] < 2.0


def test_idm_gap_term_at_the_desired_gap():
    v = 10.0
    desired = 2.0 + 1.2 * v
    assert expert_geometry.idm_gap_acc(v, v, desired, CFG) == pytest.approx(-CFG.max_acc)
    assert expert_geometry.idm_gap_acc(v, v, 4 * desired, CFG) == pytest.approx(-CFG.max_acc / 16)


@pytest.mark.parametrize("heading", [0.0, math.pi / 2, -2.0])
def test_plan_from_states_is_in_the_ego_frame(heading):
    """States moving straight along the ego's heading at 10 m/s give plan (5 (i + 1), 0) whatever the heading."""
    t = np.arange(0, 17) * CFG.rollout_dt
    start = np.array([30.0, -12.0])
    xy = start + 10.0 * t[:, None] * np.array([math.cos(heading), math.sin(heading)])
    states = np.concatenate([xy, np.full((17, 1), heading), np.full((17, 1), 10.0)], 1)
    pose = np.array([*highway.he_to_global(start), highway.he_heading_to_yaw(heading)])
    plan = expert_geometry.plan_from_states(states, pose, CFG.per_keyframe)
    expected = np.stack([5.0 * np.arange(1, PLAN_STEPS + 1), np.zeros(PLAN_STEPS)], -1)
    np.testing.assert_allclose(plan, expected, atol=1e-9)


def _ego_states(speed: float, steps: int = 16) -> np.ndarray:
    t = np.arange(steps + 1) * CFG.rollout_dt
    return np.stack([speed * t, np.zeros_like(t), np.zeros_like(t), np.full_like(t, speed)], -1)


def test_interaction_finds_the_first_collision_half_steps():
    states = _ego_states(10.0)
    boxes = np.tile([7.5, 0.0, 5.0, 2.0, 0.0], (len(states), 1, 1))  # a parked car 7.5 m ahead
    vels = np.zeros((len(states), 1, 2))
    hit, shortfall, risk = expert_geometry.interaction(states, boxes, vels, CFG)
    # at step 1 the ego front is at 2.5 + 2.04 < 5.0 (the car's rear); half-way to step 2 it is at 5.79 > 5.0
    assert hit == 1.5
    assert shortfall == pytest.approx(1.0 - 0.5 * 1.5 / CFG.steps)  # gap 0 at step 1.5: full shortfall, weighted
    assert 0.0 < risk <= 1.0


def test_interaction_clearance_shortfall_known_value():
    """A parked car whose rear is 0.5 m from the standing ego's front: shortfall (1 - 0.5 / 1)^2 = 0.25 at once."""
    states = _ego_states(0.0)
    boxes = np.tile([2.042 + 0.5 + 2.5, 0.0, 5.0, 2.0, 0.0], (len(states), 1, 1))
    hit, shortfall, _ = expert_geometry.interaction(states, boxes, np.zeros((len(states), 1, 2)), CFG)
    assert hit is None and shortfall == pytest.approx(0.25, abs=1e-3)


def test_interaction_clear_road():
    states = _ego_states(10.0)
    boxes = np.tile([7.5, 30.0, 5.0, 2.0, 0.0], (len(states), 1, 1))  # 30 m to the side
    hit, shortfall, risk = expert_geometry.interaction(states, boxes, np.zeros((len(states), 1, 2)), CFG)
    assert hit is None and shortfall == 0.0 and risk < 1e-2


def test_interaction_catches_a_fast_crossing_between_steps():
    """A car crossing at 40 m/s sits left of the ego at step k and right of it at step k + 1."""
    states = _ego_states(0.0)
    t = np.arange(len(states)) * CFG.rollout_dt
    y = -5.0 + 40.0 * (t - 0.25 * 4)  # at y = -5 at step 4, +5 at step 5
    boxes = np.stack(
        [np.zeros_like(t), y, np.full_like(t, 5.0), np.full_like(t, 2.0), np.full_like(t, math.pi / 2)], -1
    )
    hit, _, _ = expert_geometry.interaction(states, boxes[:, None], np.zeros((len(t), 1, 2)), CFG)
    assert hit == 4.5


def _world(family: str, **overrides) -> W.World:
    world = W.World(families.family_config(family, **overrides))
    world.reset(11)
    return world


def test_candidates_respect_limits():
    world = _world("roundabout")
    expert = E.Expert()
    expert.reset(world)
    limit = world.config.ego_speed_limit
    for cand in expert.candidates(world):
        speeds = cand.states[:, 3]
        assert np.all(speeds >= 0.0) and np.all(speeds <= limit + 1e-9)
        acc = np.diff(speeds) / CFG.rollout_dt
        assert np.all(acc <= CFG.max_acc + 1e-6) and np.all(acc >= -CFG.max_dec - 1e-6)


def test_branch_and_bound_matches_exhaustive_scoring():
    world = _world("intersection")
    expert = E.Expert()
    expert.reset(world)
    for _ in range(3):
        world.step(expert.plan(world))
    candidates = expert.candidates(world)
    exhaustive = [expert.score(world, c) for c in candidates]
    for c, cost in zip(candidates, exhaustive, strict=True):
        assert cost >= expert.optimistic_cost(c) - 1e-9  # the bound really is a lower bound
    best = expert.choose(world, expert.candidates(world))
    assert best.cost == pytest.approx(min(exhaustive))


def test_rollout_does_not_touch_the_world():
    world = _world("highway", traffic=20)
    before = [(v.position.copy(), v.speed) for v in world.road.vehicles]
    expert = E.Expert()
    expert.reset(world)
    expert.plan(world)
    after = [(v.position.copy(), v.speed) for v in world.road.vehicles]
    for (p0, s0), (p1, s1) in zip(before, after, strict=True):
        assert np.array_equal(p0, p1) and s0 == s1


@pytest.mark.parametrize("family", ["intersection", "merge"])
def test_short_expert_episode_has_no_crash_and_progresses(family):
    world = W.World(families.family_config(family, episode_keyframes=8))
    result = E.run_episode(world, E.Expert(), E.episode_seed(3, family, 0))
    assert not result.collided
    assert result.completion > 0.1 and result.decisions == result.keyframes == world.keyframe
    frames = world.frames(f"{family}-000000")
    assert len(frames) == result.keyframes + 1


def test_summarize_known_values():
    rows = [
        E.EpisodeResult("merge", 1, True, False, 0.5, 10, 10, 2.0),
        E.EpisodeResult("merge", 2, False, True, 1.0, 20, 20, 3.0),
    ]
    stats = E.summarize(rows)["merge"]
    assert stats["episodes"] == 2 and stats["collision_pct"] == 50.0 and stats["completion_pct"] == 75.0
    assert stats["completed_pct"] == 50.0 and stats["off_road_pct"] == 50.0
    assert stats["decisions_per_s"] == pytest.approx(6.0) and stats["collided_seeds"] == [1]
    assert "| merge | 2 | 50.0 | 75.0 |" in E.format_stats(E.summarize(rows))


def test_episode_seeds_are_distinct_and_deterministic():
    seeds = {E.episode_seed(0, f, i) for f in families.FAMILIES for i in range(20)}
    assert len(seeds) == 20 * len(families.FAMILIES)
    assert E.episode_seed(0, "merge", 3) == E.episode_seed(0, "merge", 3)


def test_box_gap_hand_cases():
    """geometry.box_gap (added for the expert): separated, touching-free, rotated and overlapping boxes."""
    import torch

    from gamead.geometry import box_gap

    a = torch.tensor([0.0, 0.0, 4.0, 2.0, 0.0])  # x in [-2, 2], y in [-1, 1]
    b = torch.tensor(
        [
            [7.0, 0.0, 4.0, 2.0, 0.0],
            [0.0, 5.0, 4.0, 2.0, 0.0],
            [1.0, 0.0, 4.0, 2.0, 0.3],
            [5.0, 4.0, 2.0, 2.0, math.pi / 4],
        ]
    )
    # the rotated square's edge x + y = 5 + 4 - sqrt(2) passes 3.2426 m from the corner (2, 1)
    expected = [3.0, 3.0, 0.0, (9.0 - math.sqrt(2.0) - 3.0) / math.sqrt(2.0)]
    np.testing.assert_allclose(box_gap(a, b).numpy(), expected, atol=1e-6)
    assert box_gap(b, a).shape == (4,)
    np.testing.assert_allclose(box_gap(b, a).numpy(), expected, atol=1e-6)  # symmetric


def test_conflict_zones_cover_the_junction_not_the_approach():
    world = _world("intersection")
    path = world.paths[0]
    zone = expert_geometry.conflict_zones(world.road.network, path)
    s_ego = path.project(world.ego.position)[0]
    assert not zone[path.s <= s_ego].any()  # the ego starts on its own approach, away from crossing lanes
    # the junction (where the route leaves the approach lane) is a conflict zone
    approach = world.road.network.get_lane(path.lanes[0])
    assert zone[(path.s > approach.length - 2.0) & (path.s < approach.length + 5.0)].any()


def test_continuation_starts_where_the_ego_is():
    world = _world("roundabout")
    expert = E.Expert()
    expert.reset(world)
    world.step(expert.plan(world))
    cont = expert._continuation(world, expert.previous)
    np.testing.assert_allclose(cont.states[0, :2], world.ego.position, atol=1e-6)
    assert cont.states.shape == expert.previous.states.shape
    assert np.all(np.diff(cont.states[-CFG.per_keyframe - 1 :, 3]) <= 1e-12)  # the appended tail brakes


def test_the_continuation_starts_where_the_ego_is_not_where_the_plan_put_it():
    """The PID ego runs up to 2-5 m ahead of its plan (highway seeds 20006, 20021, 20033): a continuation judged from
    the plan's position looked clear of the car the ego then hit."""
    world = _world("highway")
    expert = E.Expert()
    expert.reset(world)
    world.step(expert.plan(world))
    ahead = 2.0 * np.array([math.cos(world.ego.heading), math.sin(world.ego.heading)])
    world.ego.position = world.ego.position + ahead  # where a lagging plan leaves a faster ego
    world.ego.speed += 2.0
    cont = expert._continuation(world, expert.previous)
    np.testing.assert_allclose(cont.states[0, :2], world.ego.position, atol=1e-9)
    assert cont.states[0, 3] == pytest.approx(world.ego.speed)
    planned = expert.previous.states[CFG.per_keyframe :, :2]
    np.testing.assert_allclose(cont.states[: len(planned), :2] - planned, np.broadcast_to(ahead, planned.shape),
                               atol=1e-9)  # fmt: skip
