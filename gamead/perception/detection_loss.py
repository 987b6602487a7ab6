"""The detection head's loss, SparseDrive's: Hungarian matching per decoder layer (focal
class cost + weighted L1 box cost), then focal classification, L1 box, BCE centerness and focal yawness, each summed
over the layers and divided by the number of GT boxes. `sigmoid_focal_loss` and `hungarian` are the ones every set
loss here uses (the online map head's, and the planner's mode scores in gamead/losses.py).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment

from gamead.config import DetectionLossConfig
from gamead.outputs import DecoderPrediction, HeadOutput
from gamead.perception.detection import QualityIndex
from gamead.perception.instance_bank import AnchorIndex, boxes_to_anchor
from gamead.types import Batch


@dataclasses.dataclass
class DetectionTargets:
    """GT boxes of a batch.

    Attributes:
        anchor: (B, N, 11) GT boxes in AnchorIndex layout.
        label: (B, N) int64 class index.
        mask: (B, N) bool real boxes.
    """

    anchor: torch.Tensor
    label: torch.Tensor
    mask: torch.Tensor

    @classmethod
    def from_batch(cls, batch: Batch, min_points: int = 0, max_range: float | None = None) -> DetectionTargets:
        """From a Batch's agent_boxes (B, N, 7), agent_velocity (B, N, 2), agent_class and agent_mask (B, N).

        Boxes with fewer than `min_points` LiDAR points (agent_num_points) are left out, and with `max_range` those
        whose centre lies outside the square |x|, |y| <= max_range m. Training uses both (DetectionLossConfig): a
        box nobody can see, or one 250 m down a highway, is a target no query can reach, and its metres of L1 swamp
        the loss of the boxes in range.
        """
        anchor = boxes_to_anchor(batch.agent_boxes.float(), batch.agent_velocity.float())
        mask = batch.agent_mask.bool() & (batch.agent_num_points >= min_points)
        if max_range is not None:
            mask = mask & (batch.agent_boxes[..., :2].abs() <= max_range).all(-1)
        return cls(anchor, batch.agent_class.long(), mask)


def sigmoid_focal_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float, gamma: float) -> torch.Tensor:
    """Element-wise sigmoid focal loss (Lin et al. 2017), the same shape as `logits`; `target` in [0, 1].

    FL = alpha_t (1 - p_t)^gamma BCE(logits, target), p_t = p target + (1 - p)(1 - target), alpha_t likewise.
    """
    prob = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p_t = prob * target + (1 - prob) * (1 - target)
    alpha_t = alpha * target + (1 - alpha) * (1 - target)
    return alpha_t * (1 - p_t) ** gamma * ce


def focal_class_cost(logits: torch.Tensor, alpha: float, gamma: float) -> torch.Tensor:
    """Matching cost of assigning each query (row) to a GT of each class (column): the focal loss of target 1 minus
    that of target 0, from logits (Q, K) -> (Q, K) (lower = better match)."""
    prob = logits.sigmoid()
    pos = alpha * (1 - prob) ** gamma * -(prob + 1e-8).log()
    neg = (1 - alpha) * prob**gamma * -(1 - prob + 1e-8).log()
    return pos - neg


def hungarian(cost: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Minimum-cost assignment of a (Q, N) cost matrix (scipy). Returns (query indices, GT indices), int64."""
    if cost.numel() == 0:
        empty = torch.zeros(0, dtype=torch.long, device=cost.device)
        return empty, empty
    c = cost.detach().double().cpu().numpy()
    c = np.nan_to_num(c, nan=1e6, posinf=1e6, neginf=-1e6)
    rows, cols = linear_sum_assignment(c)
    return torch.as_tensor(rows, device=cost.device), torch.as_tensor(cols, device=cost.device)


def match_boxes(
    pred: DecoderPrediction, targets: DetectionTargets, cfg: DetectionLossConfig
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Hungarian matching per batch element: focal class cost + weighted L1 box cost (cfg.match_code_weights, else
    the loss's code_weights). Returns [(q_idx, gt_idx)]."""
    weights = pred.anchor.new_tensor(cfg.code_weights if cfg.match_code_weights is None else cfg.match_code_weights)
    out = []
    for b in range(pred.anchor.shape[0]):
        gt = targets.mask[b].nonzero().squeeze(1)
        labels = targets.label[b, gt]
        cls_cost = focal_class_cost(pred.cls_logits[b], cfg.focal_alpha, cfg.focal_gamma)[:, labels]  # (Q, N)
        box_cost = ((pred.anchor[b, :, None] - targets.anchor[b, gt][None]).abs() * weights).sum(-1)  # (Q, N)
        q_idx, g_idx = hungarian(cfg.match_cls * cls_cost + cfg.match_box * box_cost)
        out.append((q_idx, gt[g_idx]))
    return out


@dataclasses.dataclass
class DetectionLosses:
    """Weighted detection losses summed over decoder layers (each a scalar tensor).

    Attributes:
        cls: focal classification.  box: L1 box.  centerness: BCE.  yawness: focal.
    """

    cls: torch.Tensor
    box: torch.Tensor
    centerness: torch.Tensor
    yawness: torch.Tensor

    @property
    def total(self) -> torch.Tensor:
        return self.cls + self.box + self.centerness + self.yawness


def detection_loss(
    output: HeadOutput, targets: DetectionTargets, cfg: DetectionLossConfig
) -> tuple[DetectionLosses, list[tuple[torch.Tensor, torch.Tensor]]]:
    """Losses of every layer (each matched separately), times `cfg.weight`. Returns the losses and the last layer's
    matching."""
    num_gt = targets.mask.sum().clamp_min(1).to(output.feature.dtype)
    terms = {k: output.feature.new_zeros(()) for k in ("cls", "box", "centerness", "yawness")}
    matching: list = []
    for pred in output.layers:
        matching = match_boxes(pred, targets, cfg)
        for key, value in _layer_losses(pred, targets, matching, cfg).items():
            terms[key] = terms[key] + value / num_gt
    return DetectionLosses(**{k: v * cfg.weight for k, v in terms.items()}), matching


def _layer_losses(
    pred: DecoderPrediction,
    targets: DetectionTargets,
    matching: list[tuple[torch.Tensor, torch.Tensor]],
    cfg: DetectionLossConfig,
) -> dict[str, torch.Tensor]:
    if pred.quality is None:
        raise ValueError("detection_loss: the predictions have no quality logits (a detection head's layers have)")
    cls_target = torch.zeros_like(pred.cls_logits)
    batch_idx = torch.cat([torch.full_like(q, b) for b, (q, _) in enumerate(matching)])
    q_idx = torch.cat([q for q, _ in matching])
    g_idx = torch.cat([g for _, g in matching])
    cls_target[batch_idx, q_idx, targets.label[batch_idx, g_idx]] = 1.0
    cls = sigmoid_focal_loss(pred.cls_logits, cls_target, cfg.focal_alpha, cfg.focal_gamma).sum()
    box_pred, box_gt = pred.anchor[batch_idx, q_idx], targets.anchor[batch_idx, g_idx]  # (M, 11)
    box = ((box_pred - box_gt).abs() * box_pred.new_tensor(cfg.code_weights)).sum()
    quality = pred.quality[batch_idx, q_idx]  # (M, 2)
    centre_error = (box_pred[:, : AnchorIndex.Z + 1] - box_gt[:, : AnchorIndex.Z + 1]).norm(dim=-1)
    centerness_target = torch.exp(-centre_error).detach()
    yaw = slice(AnchorIndex.SIN_YAW, AnchorIndex.COS_YAW + 1)
    yawness_target = ((box_pred[:, yaw] * box_gt[:, yaw]).sum(-1) > 0).to(quality.dtype).detach()
    centerness = F.binary_cross_entropy_with_logits(
        quality[:, QualityIndex.CENTERNESS], centerness_target, reduction="sum"
    )
    yawness = sigmoid_focal_loss(quality[:, QualityIndex.YAWNESS], yawness_target, cfg.focal_alpha, cfg.focal_gamma)
    return {
        "cls": cfg.cls_weight * cls,
        "box": cfg.box_weight * box,
        "centerness": cfg.centerness_weight * centerness,
        "yawness": cfg.yawness_weight * yawness.sum(),
    }
