"""Detection AP by centre distance, the nuScenes way, for any store (the world's included) without the devkit.

nuscenes-devkit's DetectionEval needs the nuScenes tables; the world has none. This module computes the devkit's
detection AP (detection_cvpr_2019) from our own boxes, with the devkit's rules:

- Both GT and predictions are kept only within `max_range` metres (xy) of the ego; the devkit's ranges are per class
  (40-50 m), the camera study uses 30 m for every class. GT with fewer than `min_points` points is dropped, as the
  devkit drops GT boxes without a LiDAR point (the world counts points of unoccluded agents in its perception range).
- Per class and distance threshold (0.5, 1, 2, 4 m), predictions of every frame are ranked by score; each takes the
  nearest unmatched GT box of its class in its frame (xy centre distance) and is a true positive when that distance is
  below the threshold.
- The precision is sampled at 101 recall points (0 %, 1 %, ..., 100 %; 0 beyond the highest recall), the points up
  to `min_recall` (10 %) are dropped, `min_precision` (0.1) is subtracted and clipped at 0, and AP is the mean over
  what is left divided by 1 - min_precision. mAP averages the thresholds, then the classes with GT.

`tests/metrics/test_center_ap.py` checks these numbers against the devkit's own `accumulate` and `calc_ap` on random
frames, so the two agree wherever scores are not tied.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from gamead.metrics.detection import FrameDetections
from gamead.types import AGENT_CLASSES

THRESHOLDS: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
"""Centre-distance thresholds in metres (the devkit's detection_cvpr_2019)."""
MIN_RECALL = 0.1
MIN_PRECISION = 0.1
RECALL_POINTS = 101

VEHICLE_CLASSES: tuple[str, ...] = ("car", "truck", "construction_vehicle", "bus", "trailer")
"""The classes a 'vehicle AP' averages (those with GT)."""


def match_frame(pred_xy: np.ndarray, pred_score: np.ndarray, gt_xy: np.ndarray, threshold: float) -> np.ndarray:
    """True-positive flags (Q,) of one frame and class: predictions by descending score, each takes the nearest
    unmatched GT and counts when that distance is below `threshold` (the devkit's strict `<`)."""
    tp = np.zeros(len(pred_xy), bool)
    if not len(gt_xy) or not len(pred_xy):
        return tp
    dist = np.linalg.norm(pred_xy[:, None, :] - gt_xy[None, :, :], axis=-1)
    taken = np.zeros(len(gt_xy), bool)
    for q in np.argsort(-pred_score, kind="stable"):
        row = np.where(taken, np.inf, dist[q])
        g = int(np.argmin(row))
        if row[g] < threshold:
            tp[q], taken[g] = True, True
    return tp


def average_precision(scores: np.ndarray, tp: np.ndarray, num_gt: int,
                      min_recall: float = MIN_RECALL, min_precision: float = MIN_PRECISION) -> float:  # fmt: skip
    """The devkit's AP of ranked detections (score, TP flag) against `num_gt` GT boxes: NaN without GT, 0 without a
    true positive."""
    if num_gt == 0:
        return float("nan")
    if not tp.any():
        return 0.0
    order = np.argsort(-scores, kind="stable")
    hits = np.cumsum(tp[order])
    misses = np.cumsum(~tp[order])
    precision = hits / (hits + misses)
    recall = hits / float(num_gt)
    sampled = np.interp(np.linspace(0.0, 1.0, RECALL_POINTS), recall, precision, right=0)
    kept = sampled[round(100 * min_recall) + 1 :] - min_precision
    return float(np.clip(kept, 0.0, None).mean() / (1.0 - min_precision))


def _in_range(xy: np.ndarray, max_range: float) -> np.ndarray:
    return np.linalg.norm(xy, axis=-1) <= max_range


def evaluate_detection_ap(
    frames: Iterable[tuple[FrameDetections, FrameDetections, np.ndarray]],
    max_range: float = 30.0,
    thresholds: Sequence[float] = THRESHOLDS,
    min_points: int = 1,
) -> dict[str, Any]:
    """AP of predicted boxes against the GT over `frames`, each (prediction, GT, GT point counts (N,)), both in the
    frame's ego frame. Returns AP per class and threshold (`AP_car_2.0`), per class (`AP_car`, mean over thresholds;
    NaN without GT), `mAP` (mean over the classes with GT), `vehicle_AP` (mean over VEHICLE_CLASSES with GT), the GT
    and prediction counts per class in range, `max_range` and `frames`."""
    per: dict[tuple[int, float], tuple[list, list]] = {(c, t): ([], []) for c in range(len(AGENT_CLASSES))
                                                        for t in thresholds}  # fmt: skip
    num_gt = np.zeros(len(AGENT_CLASSES), int)
    num_pred = np.zeros(len(AGENT_CLASSES), int)
    count = 0
    for pred, gt, points in frames:
        count += 1
        p_keep = _in_range(pred.boxes[:, :2], max_range) if len(pred.boxes) else np.zeros(0, bool)
        g_keep = (_in_range(gt.boxes[:, :2], max_range) & (points >= min_points)) if len(gt.boxes) else p_keep[:0]
        for c in range(len(AGENT_CLASSES)):
            pc, gc = p_keep & (pred.labels == c), g_keep & (gt.labels == c)
            num_gt[c] += int(gc.sum())
            num_pred[c] += int(pc.sum())
            if not pc.any():
                continue
            for t in thresholds:
                scores, flags = per[(c, t)]
                scores.append(pred.scores[pc])
                flags.append(match_frame(pred.boxes[pc, :2], pred.scores[pc], gt.boxes[gc, :2], t))
    out: dict[str, Any] = {}
    for (c, t), (scores, flags) in per.items():
        s = np.concatenate(scores) if scores else np.zeros(0)
        f = np.concatenate(flags) if flags else np.zeros(0, bool)
        out[f"AP_{AGENT_CLASSES[c]}_{t}"] = average_precision(s, f, int(num_gt[c]))
    for name in AGENT_CLASSES:
        out[f"AP_{name}"] = float(np.mean([out[f"AP_{name}_{t}"] for t in thresholds]))
    present = [name for c, name in enumerate(AGENT_CLASSES) if num_gt[c] > 0]
    out["mAP"] = float(np.mean([out[f"AP_{n}"] for n in present])) if present else float("nan")
    vehicles = [n for n in VEHICLE_CLASSES if n in present]
    out["vehicle_AP"] = float(np.mean([out[f"AP_{n}"] for n in vehicles])) if vehicles else float("nan")
    out["num_gt"] = {name: int(num_gt[c]) for c, name in enumerate(AGENT_CLASSES) if num_gt[c]}
    out["num_pred"] = {name: int(num_pred[c]) for c, name in enumerate(AGENT_CLASSES) if num_pred[c]}
    out.update(present_classes=present, max_range=max_range, frames=count)
    return out


RANGE_BANDS: tuple[float, ...] = (0.0, 10.0, 20.0, 30.0)
"""Edges (metres from the ego, xy) of the bands `errors_by_range` reports."""


def errors_by_range(
    frames: Iterable[tuple[FrameDetections, FrameDetections, np.ndarray]],
    bands: Sequence[float] = RANGE_BANDS,
    top_k: int = 50,
    radius: float = 4.0,
    min_points: int = 1,
) -> list[dict[str, Any]]:
    """Where the centre error of a detector comes from, band by band of GT range: for each GT box (with at least
    `min_points` points) whose range lies in [bands[i], bands[i + 1]), the nearest prediction of its class among the
    frame's `top_k` highest scores. It counts as found within `radius` m (the loosest AP threshold); a found box's
    error splits into the radial part (|r_pred - r_gt|, the depth a camera has to guess) and the tangential part
    (the rest of the error, perpendicular to the ray from the ego). Returns one row per band: "band" (lo, hi),
    "gt", "found" (fraction), "radial_m" and "tangential_m" (medians over the found boxes, NaN without any) and
    "score" (median score of the found predictions); "band" is a [lo, hi] list, so the rows go into JSON as they
    are."""
    rows: list[dict[str, Any]] = [{"band": [lo, hi], "gt": 0, "found": [], "radial": [], "tangential": [], "score": []}
            for lo, hi in itertools.pairwise(bands)]  # fmt: skip
    for pred, gt, points in frames:
        top = np.argsort(-pred.scores, kind="stable")[:top_k] if len(pred.scores) else np.zeros(0, int)
        p_xy, p_label, p_score = pred.boxes[top, :2], pred.labels[top], pred.scores[top]
        for g in np.flatnonzero(points >= min_points) if len(gt.boxes) else []:
            xy = gt.boxes[g, :2]
            r = float(np.linalg.norm(xy))
            band = next((i for i, row in enumerate(rows) if row["band"][0] <= r < row["band"][1]), None)
            if band is None:
                continue
            row = rows[band]
            row["gt"] += 1
            same = np.flatnonzero(p_label == gt.labels[g])
            dist = np.linalg.norm(p_xy[same] - xy, axis=-1) if len(same) else np.zeros(0)
            if not len(dist) or dist.min() >= radius:
                row["found"].append(False)
                continue
            q = same[int(np.argmin(dist))]
            radial = abs(float(np.linalg.norm(p_xy[q])) - r)
            row["found"].append(True)
            row["radial"].append(radial)
            row["tangential"].append(float(np.sqrt(max(dist.min() ** 2 - radial**2, 0.0))))
            row["score"].append(float(p_score[q]))
    median = lambda values: float(np.median(values)) if values else float("nan")  # noqa: E731
    return [{"band": row["band"], "gt": row["gt"], "found": float(np.mean(row["found"])) if row["found"] else
             float("nan"), "radial_m": median(row["radial"]), "tangential_m": median(row["tangential"]),
             "score": median(row["score"])} for row in rows]  # fmt: skip
