"""Closed-loop scores on hand-made episodes (a crash, a time-out, a clean run, off-road), bootstrap aggregation, and
the risk figures (TTC, box TTC, driven PRE, traffic speed) from hand-made world snapshots."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gamead import geometry
from gamead.metrics import closed_loop as cl
from gamead.types import AGENT_CLASSES, PLAN_STEPS
from gamead.world.labels import Snapshot


def _straight(speeds: np.ndarray, dt: float = 0.1) -> np.ndarray:
    """Ego states (S, 4) driving along x with the given speed profile."""
    x = np.concatenate([[0.0], np.cumsum((speeds[1:] + speeds[:-1]) / 2 * dt)])
    return np.stack([x, np.zeros_like(x), np.zeros_like(x), speeds], -1)


def _trace(**overrides) -> cl.EpisodeTrace:
    k = 5
    base = dict(
        route_completion=1.0,
        collided_with=None,
        timed_out=False,
        ego_states=_straight(np.full(41, 10.0)),
        sim_dt=0.1,
        keyframe_speed=np.full(k, 10.0),
        traffic_speed=np.full(k, 10.0),
        off_road=np.zeros(k, dtype=bool),
        step_distance=np.array([0.0, 5.0, 5.0, 5.0, 5.0]),
        min_ttc=np.full(k, 8.0),
        box_ttc=np.full(k, 8.0),
        risk=np.zeros((k, 6)),
        risk_mask=np.ones((k, 6), dtype=bool),
    )
    return cl.EpisodeTrace(**{**base, **overrides})


def test_clean_run():
    s = cl.score_episode(_trace())
    assert s["route_completion"] == 100.0 and s["driving_score"] == 100.0
    assert s["success"] == 1.0 and s["collision"] == 0.0 and s["timeout"] == 0.0
    assert s["efficiency"] == pytest.approx(100.0)
    assert s["comfort"] == 100.0
    assert s["min_ttc"] == 8.0 and s["min_box_ttc"] == 8.0 and s["pre"] == 0.0


def test_crash_halfway():
    ttc = np.array([8, 4, 2, 1, 0.0])
    s = cl.score_episode(_trace(route_completion=0.5, collided_with="vehicle", min_ttc=ttc, box_ttc=ttc + 0.5))
    assert s["driving_score"] == pytest.approx(50.0 * 0.6)
    assert s["success"] == 0.0 and s["collision"] == 1.0 and s["collision_vehicle"] == 1.0
    assert s["collision_static"] == 0.0 and s["collided_with"] == "vehicle"
    assert s["min_ttc"] == 0.0 and s["min_box_ttc"] == 0.5
    s = cl.score_episode(_trace(route_completion=0.5, collided_with="static"))
    assert s["driving_score"] == pytest.approx(50.0 * 0.65) and s["collision_static"] == 1.0
    s = cl.score_episode(_trace(route_completion=0.5, collided_with="pedestrian"))
    assert s["driving_score"] == pytest.approx(50.0 * 0.5)


def test_time_out():
    s = cl.score_episode(_trace(route_completion=0.8, timed_out=True))
    assert s["driving_score"] == pytest.approx(80.0 * 0.7)
    assert s["success"] == 0.0 and s["timeout"] == 1.0 and s["collision"] == 0.0


def test_off_road_share_of_distance():
    off = np.array([False, False, True, True, False])  # 10 of 20 m driven off-road
    s = cl.score_episode(_trace(off_road=off))
    assert s["off_road_pct"] == pytest.approx(50.0)
    assert s["driving_score"] == pytest.approx(100.0 * 0.5)
    assert s["success"] == 0.0 and s["off_road"] == 1.0
    s = cl.score_episode(_trace(off_road=off, collided_with="vehicle", route_completion=0.9))
    assert s["driving_score"] == pytest.approx(90.0 * 0.6 * 0.5)


def test_incomplete_route_without_infraction_is_no_success():
    s = cl.score_episode(_trace(route_completion=0.7))
    assert s["driving_score"] == pytest.approx(70.0) and s["success"] == 0.0


def test_efficiency_skips_keyframes_without_moving_traffic():
    trace = _trace(
        keyframe_speed=np.array([5.0, 10.0, 3.0, 4.0, 6.0]), traffic_speed=np.array([10, 5, np.nan, 0.1, 12])
    )
    assert cl.efficiency(trace, cl.ScoreConfig()) == pytest.approx(100.0 * (0.5 + 2.0 + 0.5) / 3)
    assert math.isnan(cl.efficiency(_trace(traffic_speed=np.full(5, np.nan)), cl.ScoreConfig()))


def test_comfort_hard_braking_fails_its_segments():
    t = np.arange(41) * 0.1
    speeds = np.where(t <= 2.0, 10.0, 10.0 - 5.0 * (t - 2.0))  # -5 m/s^2 < -4.05 from t = 2 s
    bounds = cl.ComfortBounds()
    sig = cl.comfort_signals(_straight(speeds), 0.1, bounds.window)
    np.testing.assert_allclose(sig["lon_accel"][:15], 0.0, atol=1e-9)
    np.testing.assert_allclose(sig["lon_accel"][25:], -5.0, atol=1e-9)
    np.testing.assert_allclose(sig["yaw_rate"], 0.0, atol=1e-12)
    # segments of 10 samples: [0, 10) comfortable; [10, 20) meets the kink's jerk; the rest brakes too hard
    assert cl.comfort(_straight(speeds), 0.1, bounds) == pytest.approx(100.0 / 5)


def test_comfort_tight_circle_fails_on_yaw_rate_and_lateral_accel():
    t = np.arange(31) * 0.1
    yaw = 2.0 * t  # 10 m/s on a 5 m radius: 2 rad/s, 20 m/s^2
    states = np.stack([5 * np.sin(yaw), 5 * (1 - np.cos(yaw)), yaw, np.full_like(t, 10.0)], -1)
    sig = cl.comfort_signals(states, 0.1, 7)
    np.testing.assert_allclose(sig["yaw_rate"], 2.0, atol=1e-9)
    np.testing.assert_allclose(sig["lat_accel"], 20.0, atol=1e-6)
    assert cl.comfort(states, 0.1, cl.ComfortBounds()) == 0.0
    assert math.isnan(cl.comfort(states[:2], 0.1, cl.ComfortBounds()))


def test_pre_mean_of_valid_entries():
    risk = np.zeros((5, 6))
    risk[0, 0], risk[1, 1] = 0.5, 0.3
    mask = np.zeros((5, 6), dtype=bool)
    mask[0, :2] = mask[1, :2] = True
    assert cl.score_episode(_trace(risk=risk, risk_mask=mask))["pre"] == pytest.approx(100 * 0.8 / 4)
    assert math.isnan(cl.score_episode(_trace(risk_mask=np.zeros((5, 6), dtype=bool)))["pre"])


def test_trace_validation_names_the_field():
    with pytest.raises(ValueError, match="collided_with"):
        cl.score_episode(_trace(collided_with="tree"))
    with pytest.raises(ValueError, match="off_road"):
        cl.score_episode(_trace(off_road=np.zeros(3, dtype=bool)))
    with pytest.raises(ValueError, match="route_completion"):
        cl.score_episode(_trace(route_completion=1.5))


def test_bootstrap_ci():
    mean, low, high = cl.bootstrap_ci([2.0] * 10)
    assert (mean, low, high) == (2.0, 2.0, 2.0)
    values = list(np.random.default_rng(1).normal(5.0, 1.0, 200))
    mean, low, high = cl.bootstrap_ci(values, seed=3)
    assert low < mean < high and high - low == pytest.approx(2 * 1.96 / math.sqrt(200), rel=0.2)
    assert cl.bootstrap_ci(values, seed=3) == (mean, low, high)  # seeded
    assert cl.bootstrap_ci([1.0, None, float("nan"), 3.0])[0] == 2.0
    assert all(math.isnan(v) for v in cl.bootstrap_ci([]))


def test_aggregate_rates_and_failures():
    ok = [cl.score_episode(_trace()), cl.score_episode(_trace(route_completion=0.5, collided_with="vehicle"))]
    episodes = [{**e, "status": "ok"} for e in ok] + [{"status": "failed", "error": "boom"}]
    summary = cl.aggregate(episodes, resamples=200, seed=0)
    assert summary["episodes"] == 3 and summary["failed"] == 1
    assert summary["scores"]["collision"]["mean"] == pytest.approx(50.0)  # over the episodes that ran
    assert summary["scores"]["collision"]["n"] == 2
    # a failed episode is a failed route (Bench2Drive): DS 0 and no success, counted in the mean
    assert summary["scores"]["driving_score"]["mean"] == pytest.approx((100 + 30 + 0) / 3)
    assert summary["scores"]["driving_score"]["n"] == 3
    assert summary["scores"]["success"]["mean"] == pytest.approx(100 / 3)
    assert summary["scores"]["collision"]["ci_low"] <= 50.0 <= summary["scores"]["collision"]["ci_high"]
    table = cl.format_summary(summary, "t")
    assert "col %" in table and "SR %" in table and "failed 1" in table
    empty = cl.aggregate([])
    assert empty["episodes"] == 0 and empty["scores"]["driving_score"]["n"] == 0
    assert "-" in cl.format_summary(empty)


# --- risk figures from the world's log -------------------------------------------------------------------------------


def _snap(ego, agents, vels, classes):
    n = len(agents)
    return Snapshot(
        time=0.0,
        ego=np.asarray(ego, dtype=float),
        crashed=False,
        track_id=np.arange(n),
        agent_class=np.asarray(classes, dtype=np.int64),
        agent_pose=np.concatenate([np.asarray(agents, dtype=float).reshape(n, 2), np.zeros((n, 1))], 1),
        agent_velocity=np.asarray(vels, dtype=float).reshape(n, 2),
        agent_size=np.tile([4.5, 1.8, 1.5], (n, 1)),
    )


def test_traffic_speed_and_min_ttc_from_a_snapshot():
    car, barrier = AGENT_CLASSES.index("car"), AGENT_CLASSES.index("barrier")
    snap = _snap([0, 0, 0, 10, 0], [[20, 0], [0, 10], [5, 5], [100, 0]], [[0, 0], [0, 10], [0, 0], [30, 0]],
                 [car, car, barrier, car])  # fmt: skip
    assert cl.traffic_speed(snap, 30.0) == pytest.approx((0.0 + 10.0) / 2)  # barrier and far car left out
    # the barrier at (5, 5) closes at 10 cos 45 deg: TTC = d / (d + eps) with d = sqrt(50) (below the car ahead's 2 s)
    d = math.sqrt(50.0)
    assert cl.min_ttc(snap, 50.0) == pytest.approx(d / (10.0 * 5.0 / d + geometry.TTC_EPS))
    no_barrier = _snap([0, 0, 0, 10, 0], [[20, 0], [0, 10]], [[0, 0], [0, 10]], [car, car])
    assert cl.min_ttc(no_barrier, 50.0) == pytest.approx(20.0 / (10.0 + geometry.TTC_EPS))  # the crossing car opens
    assert cl.min_ttc(_snap([0, 0, 0, 10, 0], np.zeros((0, 2)), np.zeros((0, 2)), []), 50.0) == geometry.TTC_MAX
    assert math.isnan(cl.traffic_speed(_snap([0, 0, 0, 1, 0], [[5, 0]], [[0, 0]], [barrier]), 30.0))


def test_driven_risk_matches_the_kernel_by_hand():
    from gamead.metrics.planning import PlanningMetricParams

    car = AGENT_CLASSES.index("car")
    log = [_snap([10.0 * k, 0, 0, 20, 0], [[30, 0]], [[0, 0]], [car]) for k in range(3)]  # 20 m/s at a car
    phi, mask = cl.driven_risk(log, 50.0, PlanningMetricParams())
    assert phi.shape == (3, PLAN_STEPS) and mask[0, :2].all() and not mask[0, 2:].any() and not mask[2].any()
    for t, x in enumerate((10.0, 20.0)):
        d = 30.0 - x
        ttc = min(d / (20.0 + 1e-3), 8.0)  # ego velocity: finite difference of the driven positions
        assert phi[0, t] == pytest.approx(math.exp(-ttc / 2.0 - d / 5.0), rel=1e-6)


def test_box_ttc_by_constant_velocity_projection():
    car = AGENT_CLASSES.index("car")
    ahead = _snap([0, 0, 0, 10, 0], [[20, 0]], [[0, 0]], [car])
    # the gap from the ego's front (EGO_LENGTH / 2) to the car's rear (20 - 2.25) closes at 10 m/s: 1.57 s -> 1.6 s
    assert cl.box_ttc(ahead, 50.0) == pytest.approx(1.6)
    side = _snap([0, 0, 0, 10, 0], [[0, 3.5]], [[10, 0]], [car])  # next lane, same speed: never meets
    assert cl.box_ttc(side, 50.0) == geometry.TTC_MAX
    assert cl.min_ttc(side, 50.0) == geometry.TTC_MAX
    oncoming = _snap([0, 0, 0, 10, 0], [[20, 3.5]], [[-10, 0]], [car])  # passes in the next lane
    assert cl.box_ttc(oncoming, 50.0) == geometry.TTC_MAX
    d = math.hypot(20.0, 3.5)  # the centre-point TTC calls it a threat: d / (20 x 20 / d + eps)
    assert cl.min_ttc(oncoming, 50.0) == pytest.approx(d / (400.0 / d + geometry.TTC_EPS))
    touching = _snap([0, 0, 0, 0, 0], [[3.0, 0]], [[0, 0]], [car])
    assert cl.box_ttc(touching, 50.0) == 0.0
    assert cl.box_ttc(_snap([0, 0, 0, 1, 0], np.zeros((0, 2)), np.zeros((0, 2)), []), 50.0) == geometry.TTC_MAX
