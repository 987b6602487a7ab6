"""Sparse4D v3's denoising groups (Lin et al. 2023, "Sparse4D v3", section 3.2, instance denoising; after DN-DETR,
Li et al. 2022): in training, noisy copies of the frame's GT boxes are decoded as extra detection queries and each is
trained towards its own GT, a dense and matching-free signal beside the one-to-one (Hungarian) loss of the real
queries.

Per frame the first `max_gt` detection targets are copied into `groups` groups. In a group every GT gives a positive
copy, its anchor moved by noise uniform in [-s, s] per column, and (with `negatives`) a negative copy moved by
[s, 2 s] of either sign, with s = `position_noise` for x, y, z and `shape_noise` for the log sizes, sin / cos yaw and
vx, vy (vz: 0). Positives learn their GT's class and box; negatives learn background. The queries are laid out
group-major, D = groups x M with M = N positives (+ N negatives), N the most targets of any frame of the batch;
a frame with fewer pads its rows (invalid, anchored at the origin, left out of the loss).

The decoder (sparse_decoder.ExtraQueries) decodes them in the same layers as the real queries behind a
self-attention mask, Sparse4D v3's: real queries see only real ones, a denoising query only its own group. They
never enter the instance bank's merge, its memory, the track ids or the head's output, and eval mode builds none.

Departures from Sparse4D v3: each copy keeps its own GT (Sparse4D v3 re-assigns a group's copies to the GTs by box
distance, so a negative that lands on another car learns it); the temporal part (denoising groups carried into the
next frame) is not built, since the queries must not enter the memory.
"""

from __future__ import annotations

import dataclasses

import torch

from gamead.config import DenoiseConfig, DetectionLossConfig
from gamead.outputs import DecoderPrediction, DenoiseOutput
from gamead.perception.detection_loss import DetectionTargets, sigmoid_focal_loss
from gamead.perception.instance_bank import ANCHOR_DIM, AnchorIndex


@dataclasses.dataclass
class DenoisingQueries:
    """One batch's denoising queries and what each is trained towards. D = groups x per_group.

    Attributes:
        anchor: (B, D, 11) noisy GT boxes, AnchorIndex layout, ego frame.
        target: (B, D, 11) the GT box each copies (zeros for padding).
        label: (B, D) int64 its GT's class (0 for padding).
        positive: (B, D) bool small-noise copies of a real GT.
        valid: (B, D) bool copies of a real GT (positive or negative).
        groups: number of groups.
        per_group: queries M per group.
    """

    anchor: torch.Tensor
    target: torch.Tensor
    label: torch.Tensor
    positive: torch.Tensor
    valid: torch.Tensor
    groups: int
    per_group: int

    @property
    def group_mask(self) -> torch.Tensor:
        """(D, D) bool, True = may not attend: each query sees its own group only."""
        return group_attention_mask(self.groups, self.per_group, self.anchor.device)

    def output(self, layers: list[DecoderPrediction]) -> DenoiseOutput:
        """The decoder's predictions for these queries with their targets, for the loss."""
        return DenoiseOutput(layers, self.target, self.label, self.positive, self.valid)


def group_attention_mask(groups: int, per_group: int, device: torch.device | None = None) -> torch.Tensor:
    """(G M, G M) bool block-diagonal attention mask, True = may not attend (a query of another group)."""
    group = torch.arange(groups * per_group, device=device) // per_group  # (D,) the group of each query
    return group[:, None] != group[None, :]


def noise_scale(cfg: DenoiseConfig) -> torch.Tensor:
    """(11,) the noise scale s of each anchor column: position_noise for x, y, z, shape_noise for the rest, 0 for
    vz."""
    scale = torch.full((ANCHOR_DIM,), cfg.shape_noise)
    scale[AnchorIndex.X : AnchorIndex.Z + 1] = cfg.position_noise
    scale[AnchorIndex.VZ] = 0.0
    return scale


def first_targets(mask: torch.Tensor, max_gt: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The first (up to max_gt) True columns of each row of mask (B, N_all): their index (B, N) and validity (B, N),
    N = the most any row has (capped); a row with fewer repeats its last index, marked invalid."""
    count = mask.sum(1)  # (B,)
    n = int(count.max().clamp_max(max_gt)) if mask.numel() else 0
    order = torch.argsort((~mask).to(torch.int8), dim=1, stable=True)[:, :n]  # (B, N) True columns first
    valid = torch.arange(n, device=mask.device)[None] < count[:, None]  # (B, N)
    return order, valid


def make_denoising_queries(targets: DetectionTargets, cfg: DenoiseConfig) -> DenoisingQueries | None:
    """The batch's denoising queries (module docstring), drawn from torch's global generator; None when no frame has
    a target."""
    idx, valid = first_targets(targets.mask, cfg.max_gt)  # (B, N)
    b, n = idx.shape
    if n == 0:
        return None
    gt = torch.gather(targets.anchor, 1, idx[..., None].expand(b, n, ANCHOR_DIM)) * valid[..., None]  # (B, N, 11)
    label = torch.where(valid, torch.gather(targets.label, 1, idx), torch.zeros_like(idx))  # (B, N)
    scale = noise_scale(cfg).to(gt)
    base = gt[:, None].expand(b, cfg.groups, n, ANCHOR_DIM)  # (B, G, N, 11)
    noisy = [base + (torch.rand_like(base) * 2 - 1) * scale]
    positive = [valid[:, None].expand(b, cfg.groups, n)]  # (B, G, N)
    if cfg.negatives:
        sign = torch.where(torch.rand_like(base) > 0.5, 1.0, -1.0)
        noisy.append(base + (torch.rand_like(base) + 1) * sign * scale)
        positive.append(torch.zeros_like(positive[0]))
    copies = len(noisy)
    return DenoisingQueries(
        anchor=torch.cat(noisy, 2).flatten(1, 2),  # (B, G, copies N, 11) -> (B, D, 11)
        target=base.repeat(1, 1, copies, 1).flatten(1, 2),  # (B, D, 11)
        label=label[:, None].expand(b, cfg.groups, n).repeat(1, 1, copies).flatten(1),  # (B, D)
        positive=torch.cat(positive, 2).flatten(1),  # (B, D)
        valid=valid[:, None].expand(b, cfg.groups, n).repeat(1, 1, copies).flatten(1),  # (B, D)
        groups=cfg.groups,
        per_group=copies * n,
    )


@dataclasses.dataclass
class DenoiseLosses:
    """The denoising terms summed over decoder layers (scalars).

    Attributes:
        cls: focal classification of every valid copy (negatives: background).  box: L1 box of the positives.
    """

    cls: torch.Tensor
    box: torch.Tensor


def denoise_loss(out: DenoiseOutput, loss: DetectionLossConfig, cfg: DenoiseConfig) -> DenoiseLosses:
    """Each copy against its own GT, every layer: focal classification (the detection loss's alpha, gamma and
    cls_weight) over the valid copies, weighted L1 (code_weights, box_weight) over the positives, each divided by
    the number of positives (Sparse4D v3's normaliser) and multiplied by loss.weight x cfg.weight."""
    logits = out.layers[0].cls_logits
    num_pos = out.positive.sum().clamp_min(1).to(logits.dtype)
    cls_target = torch.zeros_like(logits)  # (B, D, K)
    cls_target[out.positive] = torch.nn.functional.one_hot(out.label[out.positive], logits.shape[-1]).to(logits)
    weights = logits.new_tensor(loss.code_weights)
    cls, box = logits.new_zeros(()), logits.new_zeros(())
    for pred in out.layers:
        focal = sigmoid_focal_loss(pred.cls_logits, cls_target, loss.focal_alpha, loss.focal_gamma)  # (B, D, K)
        cls = cls + focal[out.valid].sum()
        box = box + ((pred.anchor - out.target).abs() * weights)[out.positive].sum()
    factor = loss.weight * cfg.weight / num_pos
    return DenoiseLosses(cls=factor * loss.cls_weight * cls, box=factor * loss.box_weight * box)
