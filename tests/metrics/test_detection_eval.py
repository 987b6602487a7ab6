"""Detection / tracking evaluation through nuscenes-devkit, end to end on the generated nuScenes-format dataset."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from gamead.data import nuscenes as nu
from gamead.data import nuscenes_poses as poses
from gamead.metrics import detection as det
from gamead.testing import nuscenes_fixture as fx
from gamead.types import AGENT_CLASSES, BoxIndex

pytestmark = pytest.mark.filterwarnings("ignore::gamead.data.nuscenes_sensors.CanBusMissingWarning")


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from nuscenes.nuscenes import NuScenes

    root = tmp_path_factory.mktemp("nuscenes")
    info = fx.make_nuscenes_fixture(root)
    nusc = NuScenes(info.version, str(root), verbose=False)
    config = nu.ConvertConfig(image_size=None)
    frames = [f for name in info.scenes for f in nu.convert_scene(nusc, name, None, None, config)]
    return info, nusc, frames


def _evaluate(nusc, info, detections, path):
    results = det.detection_results(nusc, detections, det.split_sample_tokens(nusc, info.split))
    det.write_results(results, path / "results.json")
    return det.evaluate_detection(nusc, path / "results.json", info.split, path / "eval")


def test_perfect_predictions_give_ap_one_on_present_classes(setup, tmp_path):
    info, nusc, frames = setup
    summary = _evaluate(nusc, info, [det.gt_detections(f) for f in frames], tmp_path)
    present = set(summary.present_classes)
    assert present == {"car", "truck", "bus", "barrier", "motorcycle", "bicycle", "pedestrian", "traffic_cone"}
    for name in AGENT_CLASSES:
        assert summary.label_aps[name] == pytest.approx(1.0 if name in present else 0.0)
    # the devkit averages over all 10 classes: the 2 absent ones count as AP 0 and TP error 1
    assert summary.mean_ap == pytest.approx(len(present) / len(AGENT_CLASSES))
    assert summary.mean_ap_present == pytest.approx(1.0)
    assert summary.tp_errors["trans_err"] == pytest.approx(2 / 10, abs=1e-6)
    assert summary.nd_score < 1.0
    from gamead import cli

    args = ["eval-nuscenes-detection", str(tmp_path / "results.json"), "--dataroot", str(info.root)]
    args += ["--version", info.version, "--split", info.split, "--out", str(tmp_path / "cli")]
    assert cli.main(args) == 0
    assert (tmp_path / "cli" / "metrics_summary.json").is_file()


def test_jittered_predictions_score_lower(setup, tmp_path):
    info, nusc, frames = setup
    rng = np.random.default_rng(0)
    jittered = []
    for frame in frames:
        d = det.gt_detections(frame)
        d.boxes = d.boxes.copy()
        d.boxes[:, [BoxIndex.X, BoxIndex.Y]] += rng.normal(0.0, 1.0, (len(d.boxes), 2))
        d.scores = rng.uniform(0.1, 1.0, len(d.boxes))
        jittered.append(d)
    summary = _evaluate(nusc, info, jittered, tmp_path)
    assert 0.0 < summary.mean_ap < 0.8
    assert all(summary.label_aps[c] < 1.0 for c in summary.present_classes)
    assert summary.tp_errors["trans_err"] > 0.2


def test_results_json_is_the_tables_boxes_back_in_global(setup, tmp_path):
    """Perfect predictions written back to global coordinates equal the sample_annotation records."""
    _, nusc, frames = setup
    frame = frames[4]
    results = det.detection_results(nusc, [det.gt_detections(frame, min_points=0)])
    path = det.write_results(results, tmp_path / "r.json")
    rows = json.loads(path.read_text())["results"]
    (token,) = rows
    anns = {
        nusc.get("sample_annotation", a)["instance_token"]: nusc.get("sample_annotation", a)
        for a in nusc.get("sample", token)["anns"]
    }
    assert len(rows[token]) == frame.num_agents
    for row, track in zip(rows[token], frame.agent_track_id, strict=True):
        ann = anns[nusc.instance[int(track)]["token"]]
        np.testing.assert_allclose(row["translation"], ann["translation"], atol=1e-9)
        np.testing.assert_allclose(row["size"], ann["size"], atol=1e-9)
        assert math.cos(poses.quaternion_yaw(row["rotation"]) - poses.quaternion_yaw(ann["rotation"])) == pytest.approx(
            1.0
        )
        np.testing.assert_allclose(row["velocity"], np.nan_to_num(nusc.box_velocity(ann["token"])[:2]), atol=1e-9)
    assert set(json.loads(path.read_text())["meta"]) >= {"use_camera", "use_lidar"}


def test_false_positives_only_score_zero_and_empty_results_are_refused(setup, tmp_path):
    info, nusc, frames = setup
    far = []
    for frame in frames:
        d = det.gt_detections(frame)
        d.boxes = d.boxes.copy()
        d.boxes[:, BoxIndex.Y] += 12.0  # every box 12 m to the side of its object: all false positives
        far.append(d)
    summary = _evaluate(nusc, info, far, tmp_path)
    assert summary.mean_ap == 0.0
    for d in far:
        keep = np.zeros(len(d.boxes), dtype=bool)
        d.boxes, d.velocity, d.labels, d.scores = d.boxes[keep], d.velocity[keep], d.labels[keep], d.scores[keep]
        d.track_ids = None
    with pytest.raises(ValueError, match="at least one box"):
        _evaluate(nusc, info, far, tmp_path)


def test_bad_detections_are_refused(setup):
    _, nusc, frames = setup
    d = det.gt_detections(frames[0])
    d.velocity = d.velocity[:, :1]
    with pytest.raises(ValueError, match="velocity"):
        det.detection_results(nusc, [d])
    d = det.gt_detections(frames[0])
    d.frame_index = 99
    with pytest.raises(ValueError, match="no keyframe 99"):
        det.detection_results(nusc, [d])
    with pytest.raises(ValueError, match="track_ids"):
        det.tracking_results(nusc, [det.FrameDetections("scene-0001", 0, d.boxes, d.velocity, d.labels, d.scores)])


def test_tracking_results_keep_tracking_classes_only(setup):
    _, nusc, frames = setup
    results = det.tracking_results(nusc, [det.gt_detections(f) for f in frames[:3]])
    rows = [r for rs in results["results"].values() for r in rs]
    assert rows and {r["tracking_name"] for r in rows} <= set(det.TRACKING_CLASSES)
    assert not any(r["tracking_name"] in ("barrier", "traffic_cone") for r in rows)


def test_tracking_eval_perfect_tracks(setup, tmp_path):
    pytest.importorskip("motmetrics")
    info, nusc, frames = setup
    results = det.tracking_results(
        nusc, [det.gt_detections(f) for f in frames], det.split_sample_tokens(nusc, info.split)
    )
    det.write_results(results, tmp_path / "tracks.json")
    metrics = det.evaluate_tracking(info.root, info.version, tmp_path / "tracks.json", info.split, tmp_path / "eval")
    assert metrics["amota"] > 0.0
