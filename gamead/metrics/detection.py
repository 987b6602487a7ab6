"""Detection and tracking evaluation through nuscenes-devkit (detection_cvpr_2019 and
tracking_nips_2019).

Our boxes live in each keyframe's canonical ego frame (gamead/data/nuscenes.py); the devkit wants global boxes in its
results-JSON format. `detection_results` / `tracking_results` do that conversion (the inverse of the converter's, using
the same canonical frame recomputed from the tables), `write_results` writes the JSON atomically, and
`evaluate_detection` / `evaluate_tracking` run DetectionEval / TrackingEval on a predefined split (val, mini_val, ...)
or a custom split of <dataroot>/<version>/splits.json.

How classes without ground truth count: the devkit averages mAP over all 10 detection classes and NDS's TP errors
over all classes too. A class with no GT box in the evaluated samples gets AP 0 and every TP error 1 (the devkit's
"no recall" values), so on a subset that lacks some classes even perfect predictions score mAP = (classes present) / 10
and an NDS below 1. `DetectionSummary.present_classes` lists the classes with GT so that their mean can be reported
beside the devkit's number (`mean_ap_present`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gamead.data.nuscenes import canonical_pose, scene_samples
from gamead.data.nuscenes_poses import canonical_box_to_global
from gamead.io import write_json
from gamead.types import AGENT_CLASSES, BoxIndex, Frame

TRACKING_CLASSES: tuple[str, ...] = ("bicycle", "bus", "car", "motorcycle", "pedestrian", "trailer", "truck")
"""Classes of the nuScenes tracking task (barrier, traffic cone and construction vehicle are excluded)."""
MOVING_SPEED = 0.2
"""m/s above which a predicted vehicle / pedestrian gets the "moving" attribute."""


@dataclasses.dataclass
class FrameDetections:
    """Predicted boxes of one keyframe, in that keyframe's canonical ego frame.

    Attributes:
        scene_id: nuScenes scene name (Frame.scene_id).
        frame_index: keyframe index in the scene (Frame.frame_index).
        boxes: (N, 7) BoxIndex layout.
        velocity: (N, 2) m/s in the same frame.
        labels: (N,) int64 indices into AGENT_CLASSES.
        scores: (N,) confidences in [0, 1].
        track_ids: optional (N,) int64 track ids (tracking results need them).
    """

    scene_id: str
    frame_index: int
    boxes: np.ndarray
    velocity: np.ndarray
    labels: np.ndarray
    scores: np.ndarray
    track_ids: np.ndarray | None = None

    def validate(self) -> FrameDetections:
        n = len(self.boxes)
        shapes = {"boxes": (n, len(BoxIndex)), "velocity": (n, 2), "labels": (n,), "scores": (n,)}
        if self.track_ids is not None:
            shapes["track_ids"] = (n,)
        for name, shape in shapes.items():
            value = np.asarray(getattr(self, name))
            if value.shape != shape:
                raise ValueError(
                    f"detections {self.scene_id}/{self.frame_index}: {name}: expected {shape}, got {value.shape}"
                )
        if n and (np.min(self.labels) < 0 or np.max(self.labels) >= len(AGENT_CLASSES)):
            raise ValueError(f"detections {self.scene_id}/{self.frame_index}: labels: expected in [0, 10)")
        if not np.isfinite(np.asarray(self.boxes, dtype=np.float64)).all():
            raise ValueError(f"detections {self.scene_id}/{self.frame_index}: boxes: contains NaN or inf")
        return self


def gt_detections(frame: Frame, min_points: int = 1) -> FrameDetections:
    """A frame's GT boxes as perfect detections (score 1), skipping boxes with fewer than `min_points` LiDAR points
    (the devkit drops such GT boxes, so predicting them would only add false positives)."""
    keep = frame.agent_num_points >= min_points
    return FrameDetections(
        frame.scene_id,
        frame.frame_index,
        frame.agent_boxes[keep],
        frame.agent_velocity[keep],
        frame.agent_class[keep],
        np.ones(int(keep.sum())),
        frame.agent_track_id[keep],
    )


def default_attribute(name: str, speed: float) -> str:
    """The attribute written for a predicted box: moving / parked vehicles, moving / standing pedestrians, cycles with
    a rider; barriers and cones have none."""
    if name in ("car", "truck", "bus", "trailer", "construction_vehicle"):
        return "vehicle.moving" if speed > MOVING_SPEED else "vehicle.parked"
    if name == "pedestrian":
        return "pedestrian.moving" if speed > MOVING_SPEED else "pedestrian.standing"
    if name in ("bicycle", "motorcycle"):
        return "cycle.with_rider"
    return ""


def sample_token_index(nusc: Any, scene_names: Iterable[str]) -> dict[tuple[str, int], str]:
    """(scene name, keyframe index) -> sample token."""
    return {(name, k): s["token"] for name in set(scene_names) for k, s in enumerate(scene_samples(nusc, name))}


def _global_box(c2g: np.ndarray, token: str, box: np.ndarray, velocity: np.ndarray) -> dict[str, Any]:
    """One results row (geometry part) of a canonical box of sample `token` with canonical -> global `c2g`."""
    translation, size, rotation = canonical_box_to_global(box, c2g)
    yaw = math.atan2(c2g[1, 0], c2g[0, 0])
    c, s = math.cos(yaw), math.sin(yaw)
    vel = [c * float(velocity[0]) - s * float(velocity[1]), s * float(velocity[0]) + c * float(velocity[1])]
    return {"sample_token": token, "translation": translation, "size": size, "rotation": rotation, "velocity": vel}


def detection_results(
    nusc: Any, detections: Sequence[FrameDetections], sample_tokens: Iterable[str] = (), max_boxes: int = 500
) -> dict[str, Any]:
    """The devkit's detection results dict. `sample_tokens`: samples to list even without detections (the devkit
    requires every sample of the evaluated split). At most `max_boxes` per sample are kept, highest scores first."""
    index = sample_token_index(nusc, [d.scene_id for d in detections])
    results: dict[str, list] = {tok: [] for tok in sample_tokens}
    for det in detections:
        det.validate()
        token = _lookup(index, det)
        rows = results.setdefault(token, [])
        c2g = canonical_pose(nusc, token)
        for i in np.argsort(-np.asarray(det.scores), kind="stable")[:max_boxes]:
            name = AGENT_CLASSES[int(det.labels[i])]
            row = _global_box(c2g, token, det.boxes[i], det.velocity[i])
            row.update(
                detection_name=name,
                detection_score=float(det.scores[i]),
                attribute_name=default_attribute(name, float(np.hypot(*det.velocity[i]))),
            )
            rows.append(row)
    return {"meta": _meta(), "results": results}


def tracking_results(
    nusc: Any, detections: Sequence[FrameDetections], sample_tokens: Iterable[str] = ()
) -> dict[str, Any]:
    """The devkit's tracking results dict (tracking classes only; track ids become strings)."""
    index = sample_token_index(nusc, [d.scene_id for d in detections])
    results: dict[str, list] = {tok: [] for tok in sample_tokens}
    for det in detections:
        det.validate()
        if det.track_ids is None:
            raise ValueError(f"detections {det.scene_id}/{det.frame_index}: track_ids: required for tracking results")
        token = _lookup(index, det)
        rows = results.setdefault(token, [])
        c2g = canonical_pose(nusc, token)
        for i in range(len(det.boxes)):
            name = AGENT_CLASSES[int(det.labels[i])]
            if name not in TRACKING_CLASSES:
                continue
            row = _global_box(c2g, token, det.boxes[i], det.velocity[i])
            row.update(tracking_name=name, tracking_score=float(det.scores[i]), tracking_id=str(int(det.track_ids[i])))
            rows.append(row)
    return {"meta": _meta(), "results": results}


def _lookup(index: dict[tuple[str, int], str], det: FrameDetections) -> str:
    key = (det.scene_id, int(det.frame_index))
    if key not in index:
        raise ValueError(f"detections: scene {det.scene_id!r} has no keyframe {det.frame_index} in the tables")
    return index[key]


def _meta() -> dict[str, bool]:
    return {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False, "use_external": False}


def write_results(results: dict[str, Any], path: str | os.PathLike) -> Path:
    """Write a results dict as JSON atomically; returns the path."""
    write_json(results, path)
    return Path(path)


def split_sample_tokens(nusc: Any, eval_set: str) -> list[str]:
    """Sample tokens of a predefined or custom (splits.json) split."""
    from gamead.data.nuscenes import split_scenes

    return [s["token"] for name in split_scenes(nusc, eval_set) for s in scene_samples(nusc, name)]


@dataclasses.dataclass
class DetectionSummary:
    """Devkit detection metrics.

    Attributes:
        mean_ap: the devkit's mAP (mean over all 10 classes; classes without GT count as 0).
        nd_score: the devkit's NDS.
        label_aps: class -> mean AP over the 4 distance thresholds.
        tp_errors: mATE, mASE, mAOE, mAVE, mAAE (means over classes, devkit).
        present_classes: classes with at least one GT box after the devkit's filters.
        mean_ap_present: mean AP over present_classes only (not the devkit's number; for small subsets).
        raw: the devkit's full metrics_summary dict.
    """

    mean_ap: float
    nd_score: float
    label_aps: dict[str, float]
    tp_errors: dict[str, float]
    present_classes: tuple[str, ...]
    mean_ap_present: float
    raw: dict[str, Any]


def evaluate_detection(
    nusc: Any,
    results_path: str | os.PathLike,
    eval_set: str,
    output_dir: str | os.PathLike,
    config_name: str = "detection_cvpr_2019",
    verbose: bool = False,
) -> DetectionSummary:
    """Run the devkit's DetectionEval on a results JSON (predefined or custom split) and summarise it.

    A results file without a single box is refused with a ValueError (the devkit fails on it with an obscure
    "Invalid box type: None").
    """
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.detection.evaluate import DetectionEval

    _require_boxes(results_path)

    evaluator = DetectionEval(
        nusc, config_factory(config_name), str(results_path), eval_set, str(output_dir), verbose=verbose
    )
    raw = evaluator.main(plot_examples=0, render_curves=False)
    present = sorted({b.detection_name for b in evaluator.gt_boxes.all})
    label_aps = {name: float(np.mean(list(aps.values()))) for name, aps in raw["label_aps"].items()}
    return DetectionSummary(
        mean_ap=float(raw["mean_ap"]),
        nd_score=float(raw["nd_score"]),
        label_aps=label_aps,
        tp_errors={k: float(v) for k, v in raw["tp_errors"].items()},
        present_classes=tuple(present),
        mean_ap_present=float(np.mean([label_aps[c] for c in present])) if present else 0.0,
        raw=raw,
    )


def _require_boxes(results_path: str | os.PathLike) -> None:
    results = json.loads(Path(results_path).read_text()).get("results", {})
    if not any(results.values()):
        raise ValueError(f"{results_path}: results: expected at least one box in some sample, got none")


def evaluate_tracking(
    dataroot: str | os.PathLike,
    version: str,
    results_path: str | os.PathLike,
    eval_set: str,
    output_dir: str | os.PathLike,
    config_name: str = "tracking_nips_2019",
    verbose: bool = False,
) -> dict[str, Any]:
    """Run the devkit's TrackingEval (it loads its own NuScenes) and return its metrics summary (amota, amotp, ...).

    Needs the `motmetrics` package, which nuscenes-devkit's tracking code imports.
    """
    try:
        from nuscenes.eval.tracking.evaluate import TrackingEval
    except ImportError as err:
        raise ImportError(f"evaluate_tracking: nuscenes-devkit's TrackingEval needs motmetrics ({err})") from err
    from nuscenes.eval.common.config import config_factory

    _require_boxes(results_path)

    evaluator = TrackingEval(
        config_factory(config_name),
        str(results_path),
        eval_set,
        str(output_dir),
        nusc_version=version,
        nusc_dataroot=str(dataroot),
        verbose=verbose,
    )
    return evaluator.main(render_curves=False)
