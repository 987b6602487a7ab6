"""The plan's post-processing: the GT command's modes, the optional risk-aware choice, collision-aware rescoring (an
ego box 4.08 x 1.73 m placed ahead of each waypoint along its heading, against confident agents along their most
likely motions; a colliding mode gets -999 unless every mode collides), the best-scoring mode. No weights: the
planner head (motion_planner.py) calls `select_plan` after its layers."""

from __future__ import annotations

import torch

from gamead import geometry
from gamead.config import PlannerConfig, RiskConfig
from gamead.outputs import LayerPrediction, ObjectTokens
from gamead.planning.risk import risk_matrix
from gamead.types import Command

NUM_COMMANDS = len(Command)
RESCORE_EGO_LENGTH = 4.08
"""Ego box length (m) of collision-aware rescoring (SparseDrive's post-processing)."""
RESCORE_EGO_WIDTH = 1.73
"""Ego box width (m) of collision-aware rescoring."""
COLLISION_PENALTY = -999.0
"""Score given to a colliding plan mode (unless every mode collides)."""
SELECT_RISK = RiskConfig(max_agents=64)
"""The risk kernel of the risk-aware mode choice (PlannerConfig.risk_select): geometry's constants, the PRE metric's,
over the 64 most confident agents (MRSA's default)."""


def agent_pose(pos: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """(..., 3) poses (x, y, yaw) of positions (..., 2) and headings (...)."""
    return torch.cat([pos, yaw[..., None]], -1)


def select_plan(
    pred: LayerPrediction,
    tokens: ObjectTokens,
    command: torch.Tensor,
    cfg: PlannerConfig,
    consistency: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The command's modes, the risk-aware choice (when cfg.risk_select > 0), collision-aware rescoring (when
    cfg.rescore), the best mode (SparseDrive's post-processing).

    The risk-aware choice subtracts cfg.risk_select x `worst_case_risk` from each mode's logit before rescoring: the
    paper's minimax reading of the decision ("the ego vehicle selects strategies under worst-case opponent
    behaviors") applied to the choice among the command's modes; an extension, off by default.

    `consistency` (B, P): RCES's term added to the scores before choosing (None: nothing added).
    Returns (plans (B, modes, T, 2), rescored logits (B, modes), chosen mode index within the command (B,)).
    """
    b, _, t, _ = pred.plan.shape
    by_command = pred.plan.view(b, NUM_COMMANDS, cfg.plan_modes, t, 2)  # (B, 3, modes, T, 2)
    score = pred.plan_score if consistency is None else pred.plan_score + consistency
    scores_by = score.view(b, NUM_COMMANDS, cfg.plan_modes)  # (B, 3, modes)
    sel = command.clamp(0, NUM_COMMANDS - 1)
    plans = by_command[torch.arange(b), sel]  # (B, modes, T, 2)
    scores = scores_by[torch.arange(b), sel]  # (B, modes)
    if cfg.risk_select:
        scores = scores - cfg.risk_select * worst_case_risk(plans.detach(), pred, tokens)
    if cfg.rescore:
        collide = plan_collisions(plans.detach(), pred, tokens, cfg)  # (B, modes)
        penalise = collide & ~collide.all(1, keepdim=True)
        scores = torch.where(penalise, torch.full_like(scores, COLLISION_PENALTY), scores)
    return plans, scores, scores.argmax(1)


def worst_case_risk(plans: torch.Tensor, pred: LayerPrediction, tokens: ObjectTokens) -> torch.Tensor:
    """(B, modes) each plan mode's largest minimax risk over the agents, in [0, 1]: `risk.risk_matrix` of the plans
    against the final motion prediction (worst agent mode, worst step, times the agent's confidence); 0 without
    agents. The same kernel as MRSA's prior and the PRE metric, evaluated whether MRSA is on or off."""
    risk = risk_matrix(
        plans, pred.motion.detach(), tokens.agent_pos, tokens.agent_confidence, tokens.agent_mask, SELECT_RISK
    )  # (B, modes, N)
    return risk.amax(-1) if risk.shape[-1] else risk.new_zeros(risk.shape[:2])


def plan_collisions(
    plans: torch.Tensor, pred: LayerPrediction, tokens: ObjectTokens, cfg: PlannerConfig
) -> torch.Tensor:
    """(B, modes) bool: whether each plan's ego box meets a confident agent along one of its cfg.rescore_motion_modes
    most likely motions (1: the most likely only, SparseDrive's rule)."""
    b, m, t, _ = plans.shape
    heading = geometry.trajectory_headings(plans)  # (B, modes, T)
    shift = cfg.ego_forward_shift * torch.stack([torch.cos(heading), torch.sin(heading)], -1)  # (B, modes, T, 2)
    size = plans.new_tensor([RESCORE_EGO_LENGTH, RESCORE_EGO_WIDTH]) * cfg.ego_box_scale
    ego = torch.cat([plans + shift, size.expand(b, m, t, 2), heading[..., None]], -1)  # (B, modes, T, 5)
    agents = agent_boxes_along_motion(pred, tokens, t, cfg.rescore_motion_modes)  # (B, N, K, T, 5)
    hit = geometry.boxes_intersect(ego[:, :, None, None], agents[:, None])  # (B, modes, N, K, T)
    valid = tokens.agent_mask & (tokens.agent_confidence >= cfg.rescore_confidence)  # (B, N)
    return (hit.flatten(3) & valid[:, None, :, None]).any(-1).any(-1)


def agent_boxes_along_motion(pred: LayerPrediction, tokens: ObjectTokens, steps: int, modes: int = 1) -> torch.Tensor:
    """(B, N, K, steps, 5) BEV boxes of each agent along its K = min(modes, A) most likely motion modes (heading from
    the motion), the most likely first; an agent without motion modes stands (K = 1, at its position)."""
    b, n, a, tm, _ = pred.motion.shape
    if a:
        k = min(modes, a)
        score = pred.motion_score
        # K = 1 keeps argmax's tie-breaking (the first best), so SparseDrive's rule drives exactly as it did before
        best = score.argmax(-1, keepdim=True) if k == 1 else geometry.top_k_indices(score, k)  # (B, N, K)
        idx = best[..., None, None].expand(-1, -1, -1, tm, 2)  # (B, N, K, Tm, 2)
        traj = pred.motion.detach().gather(2, idx)[:, :, :, :steps]  # (B, N, K, T, 2)
    else:
        k = 1
        traj = tokens.agent_pos[:, :, None, None].expand(b, n, 1, steps, 2)
    pose = agent_pose(tokens.agent_pos, tokens.agent_yaw)[:, :, None, None]  # (B, N, 1, 1, 3)
    local = geometry.to_frame(traj, pose)  # (B, N, K, T, 2) in the agent's frame at t = 0
    yaw = tokens.agent_yaw[:, :, None, None] + geometry.trajectory_headings(local)  # (B, N, K, T)
    size = tokens.agent_size[:, :, None, None].expand(-1, -1, k, traj.shape[3], -1)  # (B, N, K, T, 2)
    return torch.cat([traj, size, yaw[..., None]], -1)
