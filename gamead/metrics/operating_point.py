"""The confidence threshold at which a detector's agents are worth trusting: the best F1 operating point.

Collision-aware rescoring (planning/plan_selection.py) counts only agents with confidence >= `rescore_confidence`,
0.5 in SparseDrive. A detector trained from scratch on this machine ranks cars correctly but never reaches 0.5
(docs/camera.md), so at the reference threshold its planner sees no agent at all. `best_f1_threshold` picks, from
frames of a validation split, the threshold that maximises F1 of the planner's agents against the visible GT:

- per frame the agents are matched to the GT as the devkit matches detections (gamead.metrics.center_ap.match_frame:
  by descending confidence, each takes the nearest unmatched GT, a hit below `radius` metres);
- over all frames the agents are ranked by confidence; keeping the k best gives precision TP_k / k and recall
  TP_k / G, and F1_k = 2 TP_k / (k + G); only cuts between two distinct confidences are candidates (ties stay
  together, as a threshold keeps them);
- the threshold is the k-th confidence at the best F1 (the highest threshold among equal F1s).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

import numpy as np

from gamead.metrics.center_ap import match_frame


@dataclasses.dataclass(frozen=True)
class OperatingPoint:
    """A confidence threshold and what it gives on the frames it was chosen on.

    Attributes:
        threshold: agents with confidence >= this are kept.
        precision, recall, f1: of the kept agents against the GT.
        agents: agents over all frames (before the threshold); targets: GT boxes over all frames.
    """

    threshold: float
    precision: float
    recall: float
    f1: float
    agents: int
    targets: int


def best_f1_threshold(
    frames: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]], radius: float = 2.0
) -> OperatingPoint | None:
    """The best-F1 operating point of `frames`, each (confidence (n,), agent xy (n, 2), GT xy (m, 2)); None when no
    agent matches any GT (there is no threshold worth choosing)."""
    if not radius > 0:
        raise ValueError(f"best_f1_threshold: expected a matching radius > 0 m, got {radius}")
    scores, hits, targets = [], [], 0
    for conf, xy, gt in frames:
        conf, xy, gt = np.asarray(conf, float), np.asarray(xy, float).reshape(-1, 2), np.asarray(gt, float)
        gt = gt.reshape(-1, 2)
        if len(conf) != len(xy):
            raise ValueError(f"best_f1_threshold: {len(conf)} confidences for {len(xy)} agent centres")
        scores.append(conf)
        hits.append(match_frame(xy, conf, gt, radius))
        targets += len(gt)
    score, hit = (np.concatenate(a) if a else np.zeros(0) for a in (scores, hits))
    if not hit.any():
        return None
    order = np.argsort(-score, kind="stable")
    score, tp = score[order], np.cumsum(hit[order].astype(bool))
    cut = np.r_[score[1:] != score[:-1], True]  # the k best end here only where the next confidence is lower
    kept = np.arange(1, len(score) + 1)
    f1 = np.where(cut, 2.0 * tp / (kept + targets), -1.0)
    best = int(np.flatnonzero(f1 == f1.max())[0])  # the first, so the highest threshold, among equal F1s
    return OperatingPoint(threshold=float(score[best]), precision=float(tp[best] / kept[best]),
                          recall=float(tp[best] / targets), f1=float(f1[best]), agents=len(score),
                          targets=targets)  # fmt: skip
