"""Motion (minADE/minFDE/MR/EPA) and online-map (Chamfer AP) metrics on hand-made cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gamead.metrics import motion, online_map
from gamead.metrics.motion import MotionSample
from gamead.metrics.online_map import MapSample
from gamead.types import AGENT_CLASSES, MAP_CLASSES

CAR, PED, CONE = AGENT_CLASSES.index("car"), AGENT_CLASSES.index("pedestrian"), AGENT_CLASSES.index("traffic_cone")
T = 12


def line(start, velocity, steps=T):
    return np.asarray(start, float) + np.outer(np.arange(1, steps + 1), velocity)


def motion_sample(pred_offsets, gt_mask=None, pred_class=CAR, score=0.9, extra_pred=0):
    gt = line([10.0, 0.0], [1.0, 0.0])[None]  # (1, T, 2)
    modes = np.stack([gt[0] + off for off in pred_offsets])[None]  # (1, A, T, 2)
    q = 1 + extra_pred
    pred_traj = np.concatenate([modes, np.zeros((extra_pred, *modes.shape[1:]))]) if extra_pred else modes
    pred_pos = np.array([[10.3, 0.0]] + [[50.0, 50.0]] * extra_pred)
    return MotionSample(
        pred_pos=pred_pos,
        pred_class=np.full(q, pred_class),
        pred_score=np.full(q, score),
        pred_traj=pred_traj,
        gt_pos=np.array([[10.0, 0.0]]),
        gt_class=np.array([CAR]),
        gt_traj=gt,
        gt_mask=np.ones((1, T), bool) if gt_mask is None else gt_mask,
    )


def test_min_over_modes_known_values():
    ramp = np.stack([np.linspace(0.25, 3.0, T), np.zeros(T)], -1)  # error grows to 3 m
    offsets = [np.full((T, 2), [0.0, 1.0]), ramp]  # mode 0: 1 m everywhere; mode 1: ramp
    r = motion.evaluate_motion([motion_sample(offsets)])
    assert r["minADE_car"] == pytest.approx(min(1.0, ramp[:, 0].mean()))
    assert r["minFDE_car"] == pytest.approx(1.0)
    assert r["MR_car"] == 0.0  # mode 0's max error is 1 m
    assert r["EPA_car"] == 1.0 and math.isnan(r["minADE_pedestrian"]) and r["minADE"] == r["minADE_car"]


def test_miss_and_masked_steps():
    offsets = [np.full((T, 2), [0.0, 2.5])]
    r = motion.evaluate_motion([motion_sample(offsets)])
    assert r["MR_car"] == 1.0 and r["EPA_car"] == 0.0
    mask = np.zeros((1, T), bool)
    mask[0, :3] = True  # only 3 valid steps: FDE at step 3
    big_late = np.zeros((T, 2))
    big_late[3:, 1] = 9.0
    r2 = motion.evaluate_motion([motion_sample([big_late], gt_mask=mask)])
    assert r2["minFDE_car"] == 0.0 and r2["MR_car"] == 0.0


def test_matching_rules_class_score_and_distance():
    zero = [np.zeros((T, 2))]
    assert motion.evaluate_motion([motion_sample(zero, pred_class=PED)])["num_matched_car"] == 0
    assert motion.evaluate_motion([motion_sample(zero, score=0.1)])["num_matched_car"] == 0
    # a truck prediction matches a car GT (both are "car" for motion); an unmatched extra prediction costs EPA
    r = motion.evaluate_motion([motion_sample(zero, pred_class=AGENT_CLASSES.index("truck"), extra_pred=2)])
    assert r["num_matched_car"] == 1 and r["EPA_car"] == pytest.approx(1.0 - 0.5 * 2)
    assert motion.MOTION_CLASS_OF[CONE] == -1


def test_greedy_match_prefers_high_scores():
    pos = np.array([[0.0, 0.0], [0.5, 0.0]])
    match = motion.greedy_match(pos, np.array([0.3, 0.9]), np.array([[0.4, 0.0]]), np.ones((2, 1), bool), 2.0)
    assert match.tolist() == [-1, 0]


def test_motion_with_no_agents():
    empty = MotionSample(
        np.zeros((0, 2)),
        np.zeros(0, int),
        np.zeros(0),
        np.zeros((0, 6, T, 2)),
        np.zeros((0, 2)),
        np.zeros(0, int),
        np.zeros((0, T, 2)),
        np.zeros((0, T), bool),
    )
    r = motion.evaluate_motion([empty])
    assert math.isnan(r["minADE"]) and r["num_gt_car"] == 0


DIV, PED_X, BOUND = (MAP_CLASSES.index(c) for c in ("divider", "ped_crossing", "boundary"))


def polyline(y: float, points: int = 20) -> np.ndarray:
    return np.stack([np.linspace(0, 30, points), np.full(points, y)], -1)


def test_chamfer_of_parallel_lines():
    d = online_map.chamfer(np.stack([polyline(0.0)]), np.stack([polyline(0.7), polyline(3.0)]))
    assert d[0] == pytest.approx([0.7, 3.0], abs=1e-6)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 70), st.integers(0, 9), st.integers(2, 20), st.integers(2, 20), st.integers(0, 2**31 - 1))
def test_chamfer_equals_the_direct_point_differences(q: int, g: int, points_a: int, points_b: int, seed: int):
    rng = np.random.default_rng(seed)
    a = rng.uniform(-60.0, 60.0, (q, points_a, 2))
    b = rng.uniform(-60.0, 60.0, (g, points_b, 2))
    if q and g:
        a[0, : min(points_a, points_b)] = b[0, : min(points_a, points_b)]  # coincident points: the worst case
    direct = np.linalg.norm(a[:, None, :, None] - b[None, :, None], axis=-1)  # (Q, G, L, L')
    expected = 0.5 * (direct.min(3).mean(2) + direct.min(2).mean(2))
    got = online_map.chamfer(a, b, chunk=7)
    assert got.shape == (q, g)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-5)


def test_perfect_map_predictions_give_ap_one_and_offsets_lower():
    gt = np.stack([polyline(0.0), polyline(3.5), polyline(-4.0)])
    cls = np.array([DIV, DIV, BOUND])
    perfect = MapSample(gt.copy(), cls, np.array([0.9, 0.8, 0.7]), gt, cls)
    r = online_map.evaluate_map([perfect])
    assert r["AP_divider"] == 1.0 and r["AP_boundary"] == 1.0 and math.isnan(r["AP_ped_crossing"])
    assert r["mAP"] == 1.0
    shifted = MapSample(gt + [0.0, 0.8], cls, np.array([0.9, 0.8, 0.7]), gt, cls)  # 0.8 m off: TP at 1.0 and 1.5 only
    r2 = online_map.evaluate_map([shifted])
    assert r2["AP_divider_0.5"] == 0.0 and r2["AP_divider_1.0"] == 1.0
    assert r2["AP_divider"] == pytest.approx(2 / 3)


def test_ranking_matters_for_ap():
    gt = np.stack([polyline(0.0)])
    preds = np.stack([polyline(10.0), polyline(0.1)])  # a confident false positive, then the true one
    sample = MapSample(preds, np.array([DIV, DIV]), np.array([0.9, 0.5]), gt, np.array([DIV]))
    assert online_map.evaluate_map([sample])["AP_divider_0.5"] == pytest.approx(0.5)
    sample.pred_score = np.array([0.5, 0.9])
    assert online_map.evaluate_map([sample])["AP_divider_0.5"] == pytest.approx(1.0)


def test_average_precision_edge_cases():
    assert math.isnan(online_map.average_precision(np.zeros(0), np.zeros(0, bool), 0))
    assert online_map.average_precision(np.zeros(0), np.zeros(0, bool), 3) == 0.0
    assert online_map.average_precision(np.array([0.9, 0.8]), np.array([True, True]), 4) == pytest.approx(0.5)
