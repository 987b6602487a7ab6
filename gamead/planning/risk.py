"""The ego-agent risk matrix of MRSA (paper section "Minimax Risk-Aware Sparse Attention", stage 1).

For every ego plan mode p, agent k, agent motion mode a and step t:

    p_rel = p_agent - p_ego,  v_rel = v_agent - v_ego                      (paper eqs. for p_rel, v_rel)
    TTC   = min(d / (max(0, -(p_rel . v_rel) / |p_rel|) + eps), ttc_max)  (paper TTC equation)
    r     = exp(-TTC / tau) * exp(-d / sigma)                              (the joint exponential)
    R_pk  = max_a max_t r * clamp(s_k, 0, 1)                               (paper eqs. for R_pk)

The kernel is `geometry.pairwise_risk`, the same one the PRE metric reduces (docs/metrics.md), so the risk the
planner attends to and the risk the metric reports can never drift apart. Velocities are finite differences over the
step time (0.5 s) with the ego origin (plan) or the agent's current position (motion) prepended.

All positions are in the current ego frame (x forward, y left, metres).
"""

from __future__ import annotations

import torch

from gamead import geometry
from gamead.config import RiskConfig

DEFAULT_RISK = RiskConfig()
"""The kernel's defaults (geometry's constants), evaluated for every agent."""


def _check_shape(name: str, x: torch.Tensor, ndim: int, layout: str) -> None:
    if x.dim() != ndim or x.shape[-1] != 2:
        raise ValueError(f"risk: {name} must have shape {layout}, got {tuple(x.shape)}")


def risk_tensor(
    plan: torch.Tensor,
    motion: torch.Tensor,
    agent_pos: torch.Tensor,
    cfg: RiskConfig = DEFAULT_RISK,
) -> torch.Tensor:
    """Per-step risk r between every plan mode and every agent motion mode.

    Args:
        plan: (B, P, T, 2) ego plan waypoints, ego frame, steps 1..T (the origin is step 0, not included).
        motion: (B, N, A, T', 2) agent future positions per motion mode, ego frame, steps 1..T'.
        agent_pos: (B, N, 2) agents' current positions, ego frame (step 0 of each motion mode).
        cfg: kernel constants.

    Returns:
        r: (B, P, N, A, min(T, T')) in (0, 1]; only the first min(T, T') steps are compared.
    """
    _check_shape("plan", plan, 4, "(B, P, T, 2)")
    _check_shape("motion", motion, 5, "(B, N, A, T, 2)")
    _check_shape("agent_pos", agent_pos, 3, "(B, N, 2)")
    if motion.shape[:2] != agent_pos.shape[:2] or plan.shape[0] != motion.shape[0]:
        raise ValueError(
            f"risk: batch/agent axes disagree: plan {tuple(plan.shape)}, motion {tuple(motion.shape)}, "
            f"agent_pos {tuple(agent_pos.shape)}"
        )
    steps = min(plan.shape[2], motion.shape[3])
    plan, motion = plan[:, :, :steps], motion[:, :, :, :steps]
    ego_vel = geometry.velocity_from_positions(plan, None, cfg.dt)  # (B, P, T, 2)
    agent_vel = geometry.velocity_from_positions(motion, agent_pos[:, :, None, :], cfg.dt)  # (B, N, A, T, 2)
    return geometry.pairwise_risk(
        plan[:, :, None, None],  # (B, P, 1, 1, T, 2)
        ego_vel[:, :, None, None],
        motion[:, None],  # (B, 1, N, A, T, 2)
        agent_vel[:, None],
        tau=cfg.tau,
        sigma=cfg.sigma,
        eps=cfg.eps,
        ttc_max=cfg.ttc_max,
    )  # (B, P, N, A, T)


def risk_matrix(
    plan: torch.Tensor,
    motion: torch.Tensor,
    agent_pos: torch.Tensor,
    confidence: torch.Tensor,
    agent_mask: torch.Tensor,
    cfg: RiskConfig = DEFAULT_RISK,
) -> torch.Tensor:
    """The minimax risk matrix R (B, P, N): worst agent mode and worst step, times clamp(confidence, 0, 1).

    Args:
        plan, motion, agent_pos: as `risk_tensor`.
        confidence: (B, N) detection confidence s_k (clamped into [0, 1]).
        agent_mask: (B, N) bool, True for real agents. Padded agents get exactly 0 (their coordinates may hold
            anything, even NaN: they are replaced before the kernel so no NaN reaches values or gradients).
        cfg: the kernel constants; with `cfg.max_agents` > 0 only the `max_agents` most confident real agents are
            evaluated and the others get 0 (R never exceeds the confidence, so these are the only ones that can rank
            high; SparseDrive's ego-agent attention likewise keeps the top 50 detections). The kernel costs B*P*N*A*T
            evaluations: at the paper's scale (900 agents) this is most of MRSA's time. 0 evaluates every agent.

    Returns:
        R: (B, P, N) in [0, 1].
    """
    if torch.onnx.is_in_onnx_export() and cfg.max_agents > 0:  # one branch for any N (geometry.append_zeros)
        n, pad = agent_mask.shape[1], cfg.max_agents
        padded = _risk_matrix_of_most_confident(
            plan, geometry.append_zeros(motion, pad), geometry.append_zeros(agent_pos, pad),
            geometry.append_zeros(confidence, pad), geometry.append_zeros(agent_mask, pad), cfg,
        )  # fmt: skip
        return padded[..., :n]
    if 0 < cfg.max_agents < agent_mask.shape[1]:
        return _risk_matrix_of_most_confident(plan, motion, agent_pos, confidence, agent_mask, cfg)
    return _risk_matrix_of_every_agent(plan, motion, agent_pos, confidence, agent_mask, cfg)


def _risk_matrix_of_every_agent(
    plan: torch.Tensor,
    motion: torch.Tensor,
    agent_pos: torch.Tensor,
    confidence: torch.Tensor,
    agent_mask: torch.Tensor,
    cfg: RiskConfig,
) -> torch.Tensor:
    """risk_matrix evaluated for every agent."""
    if confidence.shape != agent_mask.shape or agent_mask.shape != agent_pos.shape[:2]:
        raise ValueError(
            f"risk_matrix: confidence {tuple(confidence.shape)} and agent_mask {tuple(agent_mask.shape)} must both be "
            f"(B, N) = {tuple(agent_pos.shape[:2])}"
        )
    if agent_mask.dtype != torch.bool:
        raise ValueError(f"risk_matrix: agent_mask must be bool, got {agent_mask.dtype}")
    mask = agent_mask[:, :, None]  # (B, N, 1)
    agent_pos = torch.where(mask, agent_pos, torch.zeros_like(agent_pos))
    motion = torch.where(mask[..., None, None], motion, torch.zeros_like(motion))  # (B, N, A, T, 2)
    r = risk_tensor(plan, motion, agent_pos, cfg)  # (B, P, N, A, T)
    worst = r.amax(dim=(-2, -1)) if r.shape[-1] * r.shape[-2] > 0 else r.new_zeros(r.shape[:3])  # (B, P, N)
    conf = torch.where(agent_mask, confidence.clamp(0.0, 1.0), torch.zeros_like(confidence))  # (B, N)
    return worst * conf[:, None, :]


def _risk_matrix_of_most_confident(
    plan: torch.Tensor,
    motion: torch.Tensor,
    agent_pos: torch.Tensor,
    confidence: torch.Tensor,
    agent_mask: torch.Tensor,
    cfg: RiskConfig,
) -> torch.Tensor:
    """risk_matrix over the `cfg.max_agents` most confident real agents, scattered back to (B, P, N), 0 elsewhere."""
    b, n, a, t, _ = motion.shape
    ranked = confidence.detach().masked_fill(~agent_mask, -torch.inf)  # (B, N)
    idx = geometry.top_k_indices(ranked, cfg.max_agents)  # (B, K)
    sub_motion = motion.gather(1, idx[:, :, None, None, None].expand(-1, -1, a, t, 2))  # (B, K, A, T, 2)
    sub_pos = agent_pos.gather(1, idx[..., None].expand(-1, -1, 2))  # (B, K, 2)
    sub_conf, sub_mask = confidence.gather(1, idx), agent_mask.gather(1, idx)  # (B, K)
    sub = _risk_matrix_of_every_agent(plan, sub_motion, sub_pos, sub_conf, sub_mask, cfg)  # (B, P, K)
    out = sub.new_zeros(b, plan.shape[1], n)  # (B, P, N)
    return out.scatter(-1, idx[:, None, :].expand(-1, plan.shape[1], -1), sub)  # (B, P, N)
