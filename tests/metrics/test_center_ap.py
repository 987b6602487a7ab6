"""Centre-distance detection AP: hand-made cases with known values, the range and point filters, empty inputs, and
agreement with nuscenes-devkit's own accumulate / calc_ap on random frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gamead.metrics.center_ap import (
    THRESHOLDS,
    average_precision,
    errors_by_range,
    evaluate_detection_ap,
    match_frame,
)
from gamead.metrics.detection import FrameDetections
from gamead.types import AGENT_CLASSES

CAR, PED = AGENT_CLASSES.index("car"), AGENT_CLASSES.index("pedestrian")


def _dets(xy, labels, scores=None) -> FrameDetections:
    xy = np.asarray(xy, float).reshape(-1, 2)
    boxes = np.zeros((len(xy), 7))
    boxes[:, :2] = xy
    boxes[:, 3:6] = 1.0
    scores = np.ones(len(xy)) if scores is None else np.asarray(scores, float)
    return FrameDetections("s", 0, boxes, np.zeros((len(xy), 2)), np.asarray(labels, np.int64), scores)


def _frame(pred_xy, pred_labels, gt_xy, gt_labels, scores=None, points=None):
    gt = _dets(gt_xy, gt_labels)
    points = np.ones(len(gt.boxes), int) if points is None else np.asarray(points)
    return _dets(pred_xy, pred_labels, scores), gt, points


def test_a_perfect_detection_scores_one_and_a_near_miss_scores_the_thresholds_it_passes() -> None:
    perfect = evaluate_detection_ap([_frame([[10, 0]], [CAR], [[10, 0]], [CAR])])
    assert perfect["AP_car"] == pytest.approx(1.0) and perfect["mAP"] == pytest.approx(1.0)
    assert math.isnan(perfect["AP_pedestrian"]) and perfect["present_classes"] == ["car"]
    near = evaluate_detection_ap([_frame([[11.5, 0]], [CAR], [[10, 0]], [CAR])])  # 1.5 m off: passes 2 and 4 m only
    assert [near[f"AP_car_{t}"] for t in THRESHOLDS] == pytest.approx([0.0, 0.0, 1.0, 1.0])
    assert near["AP_car"] == pytest.approx(0.5)
    wrong_class = evaluate_detection_ap([_frame([[10, 0]], [PED], [[10, 0]], [CAR])])
    assert wrong_class["AP_car"] == 0.0 and wrong_class["num_pred"] == {"pedestrian": 1}


def test_half_the_gt_found_gives_the_devkit_recall_clipped_value() -> None:
    # recall reaches 0.5 at precision 1: 40 of the 90 sampled points above 10 % recall hold 1 - 0.1, the rest 0
    result = evaluate_detection_ap([_frame([[5, 5]], [CAR], [[5, 5], [20, -3]], [CAR, CAR])])
    assert result["AP_car"] == pytest.approx(40 / 90)


def test_range_and_point_filters_drop_gt_and_predictions() -> None:
    far = evaluate_detection_ap([_frame([[10, 0], [40, 0]], [CAR, CAR], [[10, 0], [40, 0]], [CAR, CAR])])
    assert far["AP_car"] == pytest.approx(1.0) and far["num_gt"] == {"car": 1} and far["num_pred"] == {"car": 1}
    wider = evaluate_detection_ap([_frame([[10, 0]], [CAR], [[10, 0], [40, 0]], [CAR, CAR])], max_range=50.0)
    assert wider["AP_car"] == pytest.approx(40 / 90)  # the 40 m car now counts and is missed
    hidden = evaluate_detection_ap([_frame([[10, 0]], [CAR], [[10, 0], [20, 0]], [CAR, CAR], points=[1, 0])])
    assert hidden["AP_car"] == pytest.approx(1.0) and hidden["num_gt"] == {"car": 1}


def test_empty_inputs() -> None:
    nothing = evaluate_detection_ap([])
    assert math.isnan(nothing["mAP"]) and nothing["frames"] == 0 and nothing["present_classes"] == []
    missed = evaluate_detection_ap([_frame(np.zeros((0, 2)), [], [[3, 3]], [CAR])])
    assert missed["AP_car"] == 0.0 and missed["vehicle_AP"] == 0.0
    assert match_frame(np.zeros((0, 2)), np.zeros(0), np.ones((2, 2)), 1.0).shape == (0,)
    assert math.isnan(average_precision(np.zeros(0), np.zeros(0, bool), 0))


def test_each_gt_is_matched_once_by_the_higher_score() -> None:
    tp = match_frame(np.array([[0.0, 0.1], [0.0, 0.0]]), np.array([0.3, 0.9]), np.array([[0.0, 0.0]]), 0.5)
    assert tp.tolist() == [False, True]


def _devkit_ap(frames, class_name: str, threshold: float) -> float:
    from nuscenes.eval.common.data_classes import EvalBoxes
    from nuscenes.eval.common.utils import center_distance
    from nuscenes.eval.detection.algo import accumulate, calc_ap
    from nuscenes.eval.detection.data_classes import DetectionBox

    gt_boxes, pred_boxes = EvalBoxes(), EvalBoxes()
    for k, (pred, gt, _) in enumerate(frames):
        token = f"t{k}"
        for boxes, dets, is_pred in ((pred_boxes, pred, True), (gt_boxes, gt, False)):
            boxes.add_boxes(token, [
                DetectionBox(token, (float(b[0]), float(b[1]), 0.0), (1.0, 1.0, 1.0), (1.0, 0.0, 0.0, 0.0),
                             ego_translation=(float(b[0]), float(b[1]), 0.0), detection_name=AGENT_CLASSES[c],
                             detection_score=float(s) if is_pred else -1.0)
                for b, c, s in zip(dets.boxes, dets.labels, dets.scores)
            ])  # fmt: skip
    return calc_ap(accumulate(gt_boxes, pred_boxes, class_name, center_distance, threshold), 0.1, 0.1)


@pytest.mark.parametrize("seed", range(6))
def test_agrees_with_the_devkit_on_random_frames(seed: int) -> None:
    rng = np.random.default_rng(seed)
    classes = [CAR, PED, AGENT_CLASSES.index("bus")]
    frames = []
    for _ in range(int(rng.integers(1, 6))):
        gt_xy = rng.uniform(-25, 25, (int(rng.integers(0, 8)), 2))
        gt_labels = rng.choice(classes, len(gt_xy))
        found = rng.random(len(gt_xy)) < 0.7  # these GT get a noisy detection, and false ones come on top
        near = gt_xy[found] + rng.normal(0, 1.5, (int(found.sum()), 2))
        pred_xy = np.concatenate([near, rng.uniform(-25, 25, (int(rng.integers(0, 6)), 2))])
        pred_labels = np.concatenate([gt_labels[found], rng.choice(classes, len(pred_xy) - len(near))])
        frames.append(_frame(pred_xy, pred_labels, gt_xy, gt_labels, scores=rng.random(len(pred_xy))))
    ours = evaluate_detection_ap(frames, max_range=1e9)
    for c in classes:
        for t in THRESHOLDS:
            theirs = _devkit_ap(frames, AGENT_CLASSES[c], t)
            mine = ours[f"AP_{AGENT_CLASSES[c]}_{t}"]
            assert (mine if not math.isnan(mine) else 0.0) == pytest.approx(theirs, abs=1e-9), (c, t)


def test_errors_by_range_splits_depth_from_bearing_and_counts_misses() -> None:
    # GT car at 15 m straight ahead, predicted 2 m too far (pure depth error); GT car at 25 m to the left, predicted
    # 1 m sideways (pure bearing error) and another 3 m too near but with a lower score than the wrong-class one.
    frame = _frame(
        pred_xy=[[17, 0], [0, 25.0], [1, 25], [5, 0]], pred_labels=[CAR, PED, CAR, CAR],
        gt_xy=[[15, 0], [0, 25], [5, 0.5], [50, 0]], gt_labels=[CAR, CAR, PED, CAR], scores=[0.9, 0.8, 0.7, 0.6],
    )  # fmt: skip
    rows = errors_by_range([frame])
    assert [r["band"] for r in rows] == [[0.0, 10.0], [10.0, 20.0], [20.0, 30.0]]
    near, mid, far = rows
    assert near["gt"] == 1 and near["found"] == 0.0 and math.isnan(near["radial_m"])  # the pedestrian: no ped near
    assert mid["gt"] == 1 and mid["found"] == 1.0
    assert mid["radial_m"] == pytest.approx(2.0) and mid["tangential_m"] == pytest.approx(0.0, abs=1e-9)
    assert far["found"] == 1.0 and far["score"] == pytest.approx(0.7)  # the car, not the nearer pedestrian box
    assert far["radial_m"] == pytest.approx(np.hypot(1, 25) - 25) and far["tangential_m"] == pytest.approx(1.0, 1e-3)
    # top_k keeps only the highest scores; a GT without points and one past the last band are not counted
    assert errors_by_range([frame], top_k=1)[2]["found"] == 0.0
    hidden = _frame([[17, 0]], [CAR], [[15, 0]], [CAR], points=[0])
    assert errors_by_range([hidden])[1]["gt"] == 0
    assert all(r["gt"] == 0 and math.isnan(r["found"]) for r in errors_by_range([]))
