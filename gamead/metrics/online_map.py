"""Online-map AP with the Chamfer distance (the MapTR / SparseDrive protocol).

Polylines are resampled to 200 points by arc length; the Chamfer distance between two polylines is the mean of the two
directed mean nearest-point distances. Per class and threshold (0.5 / 1.0 / 1.5 m), predictions of all samples are
ranked by score; within its sample each prediction takes the unmatched GT of its class with the smallest Chamfer
distance, and is a true positive when that distance is within the threshold. AP is the area under the
precision-recall curve with the precision envelope (all-point interpolation); mAP averages the 3 classes x 3
thresholds (classes without GT are left out and reported as NaN).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence

import numpy as np

from gamead.geometry import resample_polyline
from gamead.types import MAP_CLASSES

THRESHOLDS: tuple[float, ...] = (0.5, 1.0, 1.5)
RESAMPLE_POINTS = 200


@dataclasses.dataclass
class MapSample:
    """Predicted and GT map elements of one keyframe (ego frame, metres).

    Attributes:
        pred: (Q, L, 2) polylines; pred_class (Q,) MAP_CLASSES indices; pred_score (Q,).
        gt: (G, L', 2) polylines; gt_class (G,).
    """

    pred: np.ndarray
    pred_class: np.ndarray
    pred_score: np.ndarray
    gt: np.ndarray
    gt_class: np.ndarray


def chamfer(a: np.ndarray, b: np.ndarray, chunk: int = 64) -> np.ndarray:
    """Chamfer distance matrix (Q, G) between polylines a (Q, L, 2) and b (G, L', 2): mean of both directions.

    Point distances come from |p|^2 + |q|^2 - 2 p.q as one matrix product per `chunk` predictions (memory: chunk x L x
    G x L' float64), clipped at 0 before the root. In float64 this agrees with the direct difference to within 1e-5 m
    at map scale (the worst case is two coincident points; tests/metrics/test_metrics_motion_map.py), far below the
    0.5 m threshold, and is several times faster than it.
    """
    out = np.zeros((len(a), len(b)))
    if len(a) == 0 or len(b) == 0:
        return out
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    (_, points_a, _), (num_b, points_b, _) = a.shape, b.shape
    flat_b = b.reshape(-1, 2)
    norm_b = (flat_b**2).sum(1)
    for start in range(0, len(a), chunk):
        flat_a = a[start : start + chunk].reshape(-1, 2)
        squared = (flat_a**2).sum(1)[:, None] + norm_b[None] - 2.0 * flat_a @ flat_b.T
        d = np.sqrt(np.maximum(squared, 0.0)).reshape(-1, points_a, num_b, points_b)  # (q, L, G, L')
        out[start : start + chunk] = 0.5 * (d.min(3).mean(1) + d.min(1).mean(2))
    return out


def _resample(lines: np.ndarray) -> np.ndarray:
    return np.stack([resample_polyline(p, RESAMPLE_POINTS) for p in lines]) if len(lines) else np.zeros((0, 1, 2))


def average_precision(scores: np.ndarray, tp: np.ndarray, num_gt: int) -> float:
    """All-point interpolated AP of ranked detections (scores, tp flags) against num_gt positives."""
    if num_gt == 0:
        return float("nan")
    if len(scores) == 0:
        return 0.0
    order = np.argsort(-scores, kind="stable")
    hits = tp[order].astype(float)
    recall = np.cumsum(hits) / num_gt
    precision = np.cumsum(hits) / np.arange(1, len(hits) + 1)
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    recall_prev = np.concatenate([[0.0], recall[:-1]])
    return float(((recall - recall_prev) * envelope).sum())


def _match_sample(dist: np.ndarray, scores: np.ndarray, threshold: float) -> np.ndarray:
    """TP flags (Q,) for one sample and class: greedy by score, each GT used once."""
    tp = np.zeros(len(scores), bool)
    taken = np.zeros(dist.shape[1], bool)
    for q in np.argsort(-scores, kind="stable"):
        if not dist.shape[1]:
            break
        row = np.where(taken, np.inf, dist[q])
        g = int(np.argmin(row))
        if row[g] <= threshold:
            tp[q], taken[g] = True, True
    return tp


def evaluate_map(samples: Iterable[MapSample], thresholds: Sequence[float] = THRESHOLDS) -> dict[str, float]:
    """AP per class and threshold (keys like AP_divider_0.5), AP per class averaged over thresholds, and mAP."""
    per: dict[tuple[int, float], tuple[list, list, int]] = {
        (c, t): ([], [], 0) for c in range(len(MAP_CLASSES)) for t in thresholds
    }
    for s in samples:
        pred, gt = _resample(s.pred), _resample(s.gt)
        for c in range(len(MAP_CLASSES)):
            p, g = s.pred_class == c, s.gt_class == c
            dist = chamfer(pred[p], gt[g])
            for t in thresholds:
                scores, flags, n = per[(c, t)]
                scores.extend(s.pred_score[p])
                flags.extend(_match_sample(dist, s.pred_score[p], t))
                per[(c, t)] = (scores, flags, n + int(g.sum()))
    out: dict[str, float] = {}
    for (c, t), (scores, flags, n) in per.items():
        out[f"AP_{MAP_CLASSES[c]}_{t}"] = average_precision(np.array(scores), np.array(flags, bool), n)
    for name in MAP_CLASSES:
        vals = [out[f"AP_{name}_{t}"] for t in thresholds]
        out[f"AP_{name}"] = float(np.mean(vals))
    valid = [out[f"AP_{n}"] for n in MAP_CLASSES if np.isfinite(out[f"AP_{n}"])]
    out["mAP"] = float(np.mean(valid)) if valid else float("nan")
    return out
