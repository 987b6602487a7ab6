"""Motion forecasting metrics in the SparseDrive / UniAD style.

Classes: "car" (every vehicle and two-wheeler class) and "pedestrian"; barriers and cones are not forecast. Per
sample, predictions with score >= 0.2 are matched greedily, highest score first, to the nearest unmatched GT of the
same class whose current centre is within 2 m. For a match, over the GT's valid future steps:

- minADE = min over modes of the mean displacement error;
- minFDE = min over modes of the error at the last valid step;
- miss when min over modes of the maximum error over time exceeds 2 m (MR = misses / matches);
- EPA = (matches whose best-mode final error is < 2 m - 0.5 x unmatched predictions) / number of GT agents.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from typing import Any

import numpy as np

from gamead.types import AGENT_CLASSES

MOTION_CLASSES: tuple[str, ...] = ("car", "pedestrian")
_TO_MOTION = {
    "car": "car",
    "truck": "car",
    "construction_vehicle": "car",
    "bus": "car",
    "trailer": "car",
    "motorcycle": "car",
    "bicycle": "car",
    "pedestrian": "pedestrian",
}
MOTION_CLASS_OF = np.array([MOTION_CLASSES.index(_TO_MOTION[c]) if c in _TO_MOTION else -1 for c in AGENT_CLASSES])
"""AGENT_CLASSES index -> MOTION_CLASSES index, -1 for classes that are not forecast."""


@dataclasses.dataclass(frozen=True)
class MotionMetricParams:
    """Attributes:
    score_threshold: predictions below this score are ignored.
    match_distance: metres between current centres for a prediction to match a GT agent.
    miss_distance: metres of maximum error that make a miss / of final error that count for EPA.
    fp_penalty: weight of unmatched predictions in EPA.
    """

    score_threshold: float = 0.2
    match_distance: float = 2.0
    miss_distance: float = 2.0
    fp_penalty: float = 0.5


@dataclasses.dataclass
class MotionSample:
    """Predictions and GT of one keyframe, in its ego frame; trajectories are absolute positions (not offsets).

    Attributes:
        pred_pos: (Q, 2) current centres of the predicted agents.
        pred_class: (Q,) AGENT_CLASSES indices.
        pred_score: (Q,) detection confidence.
        pred_traj: (Q, A, T, 2) forecast modes.
        gt_pos: (G, 2); gt_class: (G,); gt_traj: (G, T, 2); gt_mask: (G, T) bool.
    """

    pred_pos: np.ndarray
    pred_class: np.ndarray
    pred_score: np.ndarray
    pred_traj: np.ndarray
    gt_pos: np.ndarray
    gt_class: np.ndarray
    gt_traj: np.ndarray
    gt_mask: np.ndarray


def greedy_match(
    pred_pos: np.ndarray, pred_score: np.ndarray, gt_pos: np.ndarray, same_class: np.ndarray, max_dist: float
) -> np.ndarray:
    """(Q,) index of the matched GT per prediction (-1 if none), greedy by descending score, nearest first.

    same_class: (Q, G) bool, which pairs may match.
    """
    match = np.full(len(pred_pos), -1)
    if len(pred_pos) == 0 or len(gt_pos) == 0:
        return match
    dist = np.linalg.norm(pred_pos[:, None] - gt_pos[None], axis=-1)  # (Q, G)
    dist = np.where(same_class & (dist <= max_dist), dist, np.inf)
    taken = np.zeros(len(gt_pos), bool)
    for q in np.argsort(-pred_score, kind="stable"):
        row = np.where(taken, np.inf, dist[q])
        g = int(np.argmin(row))
        if np.isfinite(row[g]):
            match[q], taken[g] = g, True
    return match


def _errors(pred_traj: np.ndarray, gt_traj: np.ndarray, gt_mask: np.ndarray) -> dict[str, np.ndarray]:
    """Per matched pair (M,): minADE, minFDE (the best mode's final error) and the min-over-modes max error."""
    err = np.linalg.norm(pred_traj - gt_traj[:, None], axis=-1)  # (M, A, T)
    mask = gt_mask[:, None].astype(float)  # (M, 1, T)
    count = np.maximum(mask.sum(-1), 1.0)
    ade = (err * mask).sum(-1) / count  # (M, A)
    last = np.maximum(gt_mask.shape[1] - 1 - np.argmax(gt_mask[:, ::-1], axis=1), 0)  # (M,) last valid step
    fde = np.take_along_axis(err, last[:, None, None].repeat(err.shape[1], 1), axis=2)[..., 0]  # (M, A)
    worst = np.where(mask > 0, err, 0.0).max(-1)  # (M, A)
    return {"ade": ade.min(1), "fde": fde.min(1), "max": worst.min(1)}


def evaluate_motion(samples: Iterable[MotionSample], params: MotionMetricParams | None = None) -> dict[str, float]:
    """minADE, minFDE, MR and EPA per motion class and their mean over classes with GT (keys like minADE_car)."""
    params = params or MotionMetricParams()
    acc: dict[str, dict[str, Any]] = {
        c: {"ade": [], "fde": [], "miss": [], "hit": 0, "fp": 0, "gt": 0} for c in MOTION_CLASSES
    }
    for s in samples:
        keep = s.pred_score >= params.score_threshold
        p_cls, g_cls = MOTION_CLASS_OF[s.pred_class[keep]], MOTION_CLASS_OF[s.gt_class]
        has_future = s.gt_mask.any(1)
        same = (p_cls[:, None] == g_cls[None]) & (p_cls[:, None] >= 0) & has_future[None]
        match = greedy_match(s.pred_pos[keep], s.pred_score[keep], s.gt_pos, same, params.match_distance)
        traj = s.pred_traj[keep]
        for c, name in enumerate(MOTION_CLASSES):
            a = acc[name]
            a["gt"] += int(((g_cls == c) & has_future).sum())
            mine = p_cls == c
            matched = mine & (match >= 0)
            a["fp"] += int((mine & (match < 0)).sum())
            if matched.any():
                g = match[matched]
                e = _errors(traj[matched], s.gt_traj[g], s.gt_mask[g])
                a["ade"].extend(e["ade"])
                a["fde"].extend(e["fde"])
                a["miss"].extend(e["max"] > params.miss_distance)
                a["hit"] += int((e["fde"] < params.miss_distance).sum())
    out: dict[str, float] = {}
    for name, a in acc.items():
        n = len(a["ade"])
        out[f"minADE_{name}"] = float(np.mean(a["ade"])) if n else float("nan")
        out[f"minFDE_{name}"] = float(np.mean(a["fde"])) if n else float("nan")
        out[f"MR_{name}"] = float(np.mean(a["miss"])) if n else float("nan")
        out[f"EPA_{name}"] = (a["hit"] - params.fp_penalty * a["fp"]) / a["gt"] if a["gt"] else float("nan")
        out[f"num_gt_{name}"] = a["gt"]
        out[f"num_matched_{name}"] = n
    for key in ("minADE", "minFDE", "MR", "EPA"):
        vals = [out[f"{key}_{c}"] for c in MOTION_CLASSES if np.isfinite(out[f"{key}_{c}"])]
        out[key] = float(np.mean(vals)) if vals else float("nan")
    return out
