"""Motion and planning losses (SparseDrive's terms), pure functions of tensors.

- Motion: winner-takes-all over the A modes on the cumulative trajectories (the mode with the smallest mean
  displacement over the valid GT steps wins); sigmoid focal loss on the mode scores (target: the winner), weight 0.2;
  L1 of the winner against the GT future, weight 0.2. Object mode supervises each agent with its own GT future (there
  is no detection matching).
- Planning: the GT command's 6 modes; winner-takes-all on the cumulative plan; focal loss (weight 0.5) on the 6
  scores; L1 (weight 1.0) of the winner's per-step offsets against the GT offsets (the GT future with the origin
  prepended, differenced).
- Ego status: L1 (weight 1.0) of the 10-d prediction.
- SPA's refined anchors T_bar (when SPA is on): winner-takes-all over the GT command's modes, L1 (weight 1.0) of the
  winner's per-step offsets against the GT offsets, as the plan regression.
- Camera perception (when the outputs hold it): detection (Hungarian per layer, focal / L1 / centerness / yawness,
  perception/detection_loss.py) and online map (Hungarian over point orderings, focal + smooth L1,
  perception/online_map.py); the planner's agents then take their motion targets from the last detection layer's
  matching instead of their own GT futures.

`compute_losses` picks its terms from which outputs are present (planner, perception or both), not from the mode.
Everything is masked: padded agents, invalid future steps, zero agents and zero valid steps give finite zeros.
"""

from __future__ import annotations

import dataclasses
from typing import cast

import torch

from gamead.config import CameraConfig, ExperimentConfig, LossConfig
from gamead.outputs import LayerPrediction, Outputs, PerceptionOutput, PlannerOutput
from gamead.perception.denoising import denoise_loss
from gamead.perception.dense_heads import aux2d_loss, centre_targets, depth_loss
from gamead.perception.detection_loss import DetectionTargets, detection_loss, sigmoid_focal_loss
from gamead.perception.online_map import MapTargets, map_loss
from gamead.planning.plan_selection import NUM_COMMANDS
from gamead.types import Batch

PLANNER_TERMS = ("motion_cls", "motion_reg", "plan_cls", "plan_reg", "ego_status", "spa_anchor")
"""The planner's loss terms (LossTerms fields)."""
PERCEPTION_TERMS = (
    "det_cls", "det_box", "det_centerness", "det_yawness", "det_dn_cls", "det_dn_box", "map_cls", "map_reg", "depth",
    "aux_heatmap", "aux_offset", "aux_depth",
)  # fmt: skip
"""Camera perception's loss terms (LossTerms fields); det_dn_* only with denoising on, the last four only with the
dense heads on."""


@dataclasses.dataclass
class LossTerms:
    """Weighted loss terms (scalars); a group is None when its outputs are absent. `total` is what is back-propagated.

    Attributes:
        det_cls, det_box, det_centerness, det_yawness: detection head, summed over decoder layers and weighted by
            camera.detection.loss (its term weights and its `weight`; None without perception outputs).
        det_dn_cls, det_dn_box: the detection head's denoising queries (camera.detection.denoise; None when it is
            off, in eval mode, or when the batch has no target).
        map_cls, map_reg: online map head, weighted by camera.map.loss (None without perception outputs).
        depth: the dense depth branch's L1 (camera.dense_depth; None when it is off, 0 when the batch has no depth map).
        aux_heatmap, aux_offset, aux_depth: the 2D auxiliary head's terms (camera.aux2d; None when it is off).
        motion_cls, motion_reg, plan_cls, plan_reg, ego_status: the planner's final-layer weighted terms (None
            without a planner: camera training stage 1).
        spa_anchor: SPA's refined-anchor regression (None when SPA is off).
        total: the sum of every present term (the planner's over every supervised layer when aux_layers is on).
    """

    total: torch.Tensor
    det_cls: torch.Tensor | None = None
    det_box: torch.Tensor | None = None
    det_centerness: torch.Tensor | None = None
    det_yawness: torch.Tensor | None = None
    det_dn_cls: torch.Tensor | None = None
    det_dn_box: torch.Tensor | None = None
    map_cls: torch.Tensor | None = None
    map_reg: torch.Tensor | None = None
    depth: torch.Tensor | None = None
    aux_heatmap: torch.Tensor | None = None
    aux_offset: torch.Tensor | None = None
    aux_depth: torch.Tensor | None = None
    motion_cls: torch.Tensor | None = None
    motion_reg: torch.Tensor | None = None
    plan_cls: torch.Tensor | None = None
    plan_reg: torch.Tensor | None = None
    ego_status: torch.Tensor | None = None
    spa_anchor: torch.Tensor | None = None

    def scalars(self) -> dict[str, float]:
        """The present terms as floats, perception first, then the planner's, then total."""
        names = [*PERCEPTION_TERMS, *PLANNER_TERMS, "total"]
        return {name: float(getattr(self, name).detach()) for name in names if getattr(self, name) is not None}


def winner_index(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The mode with the smallest mean displacement over valid steps.

    pred (..., A, T, 2), gt (..., T, 2), mask (..., T) bool -> (...) int64 (0 where no step is valid).
    """
    dist = (pred - gt[..., None, :, :]).norm(dim=-1)  # (..., A, T)
    m = mask[..., None, :].float()  # (..., 1, T)
    mean = (dist * m).sum(-1) / m.sum(-1).clamp_min(1.0)  # (..., A)
    return mean.argmin(-1) if mean.shape[-1] else torch.zeros(mean.shape[:-1], dtype=torch.long)


def _gather_mode(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """x (..., A, T, 2), index (...) -> (..., T, 2)."""
    idx = index[..., None, None, None].expand(*index.shape, 1, *x.shape[-2:])  # (..., 1, T, 2)
    return x.gather(-3, idx).squeeze(-3)


def _one_hot(index: torch.Tensor, num: int, dtype: torch.dtype) -> torch.Tensor:
    return torch.nn.functional.one_hot(index, num).to(dtype) if num else index.new_zeros(*index.shape, 0).to(dtype)


def motion_loss(
    motion: torch.Tensor,
    score: torch.Tensor,
    gt: torch.Tensor,
    gt_mask: torch.Tensor,
    agent_mask: torch.Tensor,
    alpha: float = 0.25,
    gamma: float = 2.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Unweighted (focal classification, L1 regression) of the agents' motion modes.

    motion (B, N, A, T, 2), score (B, N, A), gt (B, N, T, 2), gt_mask (B, N, T), agent_mask (B, N).
    Classification is averaged over supervised agents (real, with >= 1 valid step); regression over valid steps.
    """
    step_mask = gt_mask & agent_mask[..., None]  # (B, N, T)
    supervised = step_mask.any(-1)  # (B, N)
    win = winner_index(motion, gt, step_mask)  # (B, N)
    target = _one_hot(win, motion.shape[2], score.dtype)  # (B, N, A)
    focal = sigmoid_focal_loss(score, target, alpha, gamma).sum(-1)  # (B, N)
    cls = (focal * supervised).sum() / supervised.sum().clamp_min(1)
    err = (_gather_mode(motion, win) - gt).abs().sum(-1)  # (B, N, T)
    reg = (err * step_mask).sum() / step_mask.sum().clamp_min(1)
    return cls, reg


def command_modes(x: torch.Tensor, command: torch.Tensor, modes: int) -> torch.Tensor:
    """Select the command's modes from a command-major P axis: x (B, P, ...) -> (B, modes, ...)."""
    b = x.shape[0]
    by = x.view(b, NUM_COMMANDS, modes, *x.shape[2:])  # (B, 3, modes, ...)
    return by[torch.arange(b, device=x.device), command.clamp(0, NUM_COMMANDS - 1)]


def offsets_of(traj: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-step offsets of a trajectory (..., T, 2) from the origin, and their validity (both ends valid)."""
    prev = torch.cat([torch.zeros_like(traj[..., :1, :]), traj[..., :-1, :]], -2)  # (..., T, 2)
    prev_mask = torch.cat([torch.ones_like(mask[..., :1]), mask[..., :-1]], -1)  # (..., T)
    return traj - prev, mask & prev_mask


def plan_loss(
    pred: LayerPrediction,
    gt: torch.Tensor,
    gt_mask: torch.Tensor,
    command: torch.Tensor,
    modes: int,
    alpha: float = 0.25,
    gamma: float = 2.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Unweighted (focal classification, L1 offset regression) of the GT command's plan modes.

    pred.plan / plan_offsets (B, P, T, 2), plan_score (B, P); gt (B, T, 2); gt_mask (B, T); command (B,).
    Samples without a valid GT step are not supervised.
    """
    plans = command_modes(pred.plan, command, modes)  # (B, modes, T, 2)
    offsets = command_modes(pred.plan_offsets, command, modes)
    scores = command_modes(pred.plan_score, command, modes)  # (B, modes)
    supervised = gt_mask.any(-1)  # (B,)
    win = winner_index(plans, gt, gt_mask)  # (B,)
    target = _one_hot(win, modes, scores.dtype)
    focal = sigmoid_focal_loss(scores, target, alpha, gamma).sum(-1)  # (B,)
    cls = (focal * supervised).sum() / supervised.sum().clamp_min(1)
    gt_off, off_mask = offsets_of(gt, gt_mask)  # (B, T, 2), (B, T)
    err = (_gather_mode(offsets, win) - gt_off).abs().sum(-1)  # (B, T)
    reg = (err * off_mask).sum() / off_mask.sum().clamp_min(1)
    return cls, reg


def anchor_loss(
    anchors: torch.Tensor, gt: torch.Tensor, gt_mask: torch.Tensor, command: torch.Tensor, modes: int
) -> torch.Tensor:
    """Unweighted winner-takes-all L1 of the GT command's refined anchors anchors (B, P, T, 2) against the GT plan
    gt (B, T, 2) with gt_mask (B, T), on per-step offsets (as plan_loss's regression); 0 without a valid step."""
    plans = command_modes(anchors, command, modes)  # (B, modes, T, 2)
    win = winner_index(plans, gt, gt_mask)  # (B,)
    off, _ = offsets_of(_gather_mode(plans, win), gt_mask)  # (B, T, 2)
    gt_off, off_mask = offsets_of(gt, gt_mask)  # (B, T, 2), (B, T)
    err = (off - gt_off).abs().sum(-1)  # (B, T)
    return (err * off_mask).sum() / off_mask.sum().clamp_min(1)


def ego_status_loss(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Mean L1 over (B, 10); 0 for an empty batch."""
    return (pred - gt).abs().mean() if pred.numel() else pred.sum()


def layer_losses(pred: LayerPrediction, batch: Batch, modes: int, cfg: LossConfig) -> dict[str, torch.Tensor]:
    """The four weighted motion/plan terms of one refine."""
    m_cls, m_reg = motion_loss(
        pred.motion, pred.motion_score, batch.agent_future, batch.agent_future_mask, batch.agent_mask,
        cfg.focal_alpha, cfg.focal_gamma,
    )  # fmt: skip
    p_cls, p_reg = plan_loss(
        pred, batch.ego_future, batch.ego_future_mask, batch.command, modes, cfg.focal_alpha, cfg.focal_gamma
    )
    return {
        "motion_cls": cfg.motion_cls * m_cls,
        "motion_reg": cfg.motion_reg * m_reg,
        "plan_cls": cfg.plan_cls * p_cls,
        "plan_reg": cfg.plan_reg * p_reg,
    }


def planner_losses(out: PlannerOutput, batch: Batch, plan_modes: int, cfg: LossConfig) -> dict[str, torch.Tensor]:
    """The planner's terms (PLANNER_TERMS, the final layer's) and their "total": every supervised layer's (every
    earlier layer's too when cfg.aux_layers) plus ego status. Agents are supervised with batch.agent_future."""
    layers = out.layers if cfg.aux_layers else out.layers[-1:]
    per_layer = [layer_losses(pred, batch, plan_modes, cfg) for pred in layers]
    ego = cfg.ego_status * ego_status_loss(out.ego_status, batch.ego_status)
    total = ego + sum(sum(terms.values()) for terms in per_layer)
    terms = {**per_layer[-1], "ego_status": ego}
    if out.refined_anchors is not None:
        anchors = anchor_loss(out.refined_anchors, batch.ego_future, batch.ego_future_mask, batch.command, plan_modes)
        terms["spa_anchor"] = cfg.spa_anchor * anchors
        total = total + terms["spa_anchor"]
    return {**terms, "total": total}


def matched_motion_targets(
    matching: list[tuple[torch.Tensor, torch.Tensor]], batch: Batch, num_queries: int, agent_query: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """GT futures of the planner's agent tokens through the last detection layer's Hungarian assignment, where
    SparseDrive takes its motion targets from.

    matching: per batch element (query idx, GT idx); agent_query (B, N) the query behind each agent token.
    Returns agent_future (B, N, T, 2), agent_future_mask (B, N, T) and agent_mask (B, N) (matched tokens).
    """
    b, t = batch.agent_future.shape[0], batch.agent_future.shape[2]
    future = batch.agent_future.new_zeros(b, num_queries, t, 2)
    mask = torch.zeros(b, num_queries, t, dtype=torch.bool, device=future.device)
    matched = torch.zeros(b, num_queries, dtype=torch.bool, device=future.device)
    for i, (q_idx, g_idx) in enumerate(matching):
        future[i, q_idx] = batch.agent_future[i, g_idx]
        mask[i, q_idx] = batch.agent_future_mask[i, g_idx]
        matched[i, q_idx] = True
    idx = agent_query[..., None, None].expand(-1, -1, t, 2)  # (B, N, T, 2)
    future, mask = future.gather(1, idx), mask.gather(1, idx[..., 0])  # (B, N, T, 2), (B, N, T)
    return future, mask, matched.gather(1, agent_query)  # ..., (B, N)


def perception_losses(
    perception: PerceptionOutput, batch: Batch, cfg: ExperimentConfig
) -> tuple[dict[str, torch.Tensor], Batch]:
    """Camera perception's weighted terms (PERCEPTION_TERMS), and the batch with the planner's agent targets taken
    through the last detection layer's matching (agent_future, agent_future_mask, agent_mask per agent token; the
    batch itself when no tokens were built)."""
    cam = cfg.camera
    det_cfg = cam.detection.loss
    targets = DetectionTargets.from_batch(batch, det_cfg.min_points, det_cfg.target_range)
    det, matching = detection_loss(perception.detection, targets, det_cfg)
    mp, _ = map_loss(perception.map, MapTargets.from_batch(batch), cam.map)
    terms = {
        "det_cls": det.cls, "det_box": det.box, "det_centerness": det.centerness, "det_yawness": det.yawness,
        "map_cls": mp.cls, "map_reg": mp.reg,
    }  # fmt: skip
    if perception.denoise is not None and cam.detection.denoise is not None:
        dn = denoise_loss(perception.denoise, det_cfg, cam.detection.denoise)
        terms.update({"det_dn_cls": dn.cls, "det_dn_box": dn.box})
    terms.update(dense_losses(perception, batch, targets, cam))
    if perception.agent_query is None:
        return terms, batch
    num_queries = perception.detection.feature.shape[1]
    future, future_mask, agent_mask = matched_motion_targets(matching, batch, num_queries, perception.agent_query)
    matched = dataclasses.replace(batch, agent_future=future, agent_future_mask=future_mask, agent_mask=agent_mask)
    return terms, matched


def dense_losses(
    perception: PerceptionOutput, batch: Batch, targets: DetectionTargets, cam: CameraConfig
) -> dict[str, torch.Tensor]:
    """The dense heads' terms (perception/dense_heads.py) for the maps the outputs hold: the depth branch's where the
    batch has a depth map, the 2D head's against the detection targets projected into each camera."""
    terms: dict[str, torch.Tensor] = {}
    strides = perception.features.strides
    if perception.depth is not None and cam.dense_depth is not None:
        if batch.depth is not None:
            terms["depth"] = depth_loss(perception.depth, batch.depth, strides, cam.dense_depth)
        else:  # a store without depth maps: 0, kept in the graph so every parameter has a gradient (DDP)
            # a sum of the level tensors (perception.depth holds one per feature level), so a tensor, not sum's 0
            terms["depth"] = cast(torch.Tensor, sum(level.sum() for level in perception.depth) * 0.0)
    aux = perception.aux2d
    if aux is not None and cam.aux2d is not None:
        if batch.lidar2img is None or batch.intrinsics is None or batch.images is None:
            raise ValueError("dense_losses: the 2D head's targets need batch.images, lidar2img and intrinsics")
        image_size = batch.images.shape[-2], batch.images.shape[-1]
        grid = aux.heatmap.shape[-2], aux.heatmap.shape[-1]
        centres = centre_targets(
            targets.anchor, targets.label, targets.mask, batch.lidar2img.float(), batch.intrinsics.float(),
            image_size, grid, aux.stride, aux.heatmap.shape[2], cam.aux2d,
        )  # fmt: skip
        terms.update(aux2d_loss(aux, centres, cam.aux2d))
    return terms


def compute_losses(out: Outputs, batch: Batch, cfg: ExperimentConfig) -> LossTerms:
    """Every term the outputs call for: perception's when present (camera mode), the planner's when present (both
    modes but camera stage 1), summed into `total`."""
    terms: dict[str, torch.Tensor] = {}
    total = None
    if out.perception is not None:
        perception, batch = perception_losses(out.perception, batch, cfg)
        terms.update(perception)
        total = sum(perception.values(), out.perception.detection.feature.new_zeros(()))
    if out.planner is not None:
        planner = planner_losses(out.planner, batch, cfg.planner.plan_modes, cfg.loss)
        planner_total = planner.pop("total")
        terms.update(planner)
        total = planner_total if total is None else total + planner_total
    if total is None:
        raise ValueError("compute_losses: the outputs hold neither perception nor planner outputs")
    return LossTerms(total=total, **terms)
