"""RCES: Risk-Consistent Equilibrium Stabilization (paper section "Risk-Consistent Equilibrium Stabilization").

The paper states the idea (match the current candidates to historical strategies with the Hausdorff distance; the
command gates the history) without equations. Our reading, written to avoid each mistake of
MomAD's released code:

- History: the last `history` chosen plans per batch slot (default 3, not 1), with their plan query, command, ego pose
  and timestamp, in an explicit `PlanMemory` that is passed in and returned (detached), never cached on the module.
  A slot with is_first = True (a new scene) starts from empty memory; the other slots are untouched (batch-safe).
- Frames and time: each stored plan is moved from the ego frame it was made in into the current ego frame
  (geometry.from_frame then geometry.to_frame) and aligned in time: a plan made k keyframes ago has its step t + k
  compared with the current step t, over the T - k overlapping steps (BridgeAD's alignment).
- Distance: the Hausdorff distance (geometry.hausdorff) over the overlapping steps by default, as the paper says (not a
  summed pointwise distance); "euclidean" = mean pointwise distance over the overlap, for the paper's ablation.
- Command gate: history is used only while the command is unchanged (MomAD's code does the opposite). `update` drops
  the stored plans when the command changes and `forward` ignores entries whose command differs from the current one.
- Fusion (all layers built in __init__): for candidate p, w_ph = softmax_h(-d_ph / temperature) over the usable
  history; h_p = W_h (sum_h w_ph q_h); g_p = sigmoid(W_g [q_p; h_p]);
  q'_p = q_p + exp(-min_h d_ph / temperature) g_p h_p, so the candidates that match a past plan take most of its query.
  W_h starts at zero, so q'_p = q_p at initialisation: RCES on starts as RCES off.
- Consistency in the final choice (off by default, consistency_weight = 0; the paper gives no score term):
  s'_p = s_p + consistency(p), "metres" (- weight * min_h d_ph) or "logit_spread" (the distance min-max scaled to
  the spread of the logits). Which plans: the matching that drives the fusion uses the plans of the queries before
  fusion (what RCES is given), while the consistency term uses the plans re-read from the fused queries, the very
  plans the mode is chosen among, so the term and the chosen plan agree.
A slot without usable history gets its inputs back unchanged, bit for bit.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import torch
from torch import nn

from gamead import geometry
from gamead.config import RCESConfig
from gamead.outputs import PlanMemory
from gamead.planning.sparse_attention import masked_softmax, minmax_normalise

Distance = Literal["hausdorff", "euclidean"]


def aligned_history(
    memory: PlanMemory, ego_pose: torch.Tensor, timestamp: torch.Tensor, dt: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Stored plans moved into the current ego frame and shifted in time.

    Args:
        memory: the stored plans.
        ego_pose: (B, 3) current global ego pose.
        timestamp: (B,) float64 current time in seconds.
        dt: seconds per step.

    Returns:
        aligned: (B, H, T, 2) in the current ego frame; row t is the stored step t + k (k = keyframes since the plan
            was made); rows past the overlap repeat the last overlapping point (so a point-set distance ignores them).
        overlap: (B, H) int64 number of overlapping steps T - k.
        in_time: (B, H) bool, valid entries made 0 <= k < T keyframes ago on the keyframe grid.
    """
    steps = memory.plans.shape[2]
    world = geometry.from_frame(memory.plans, memory.ego_pose[:, :, None])  # (B, H, T, 2) global
    current = geometry.to_frame(world, ego_pose[:, None, None].to(world.dtype))  # (B, H, T, 2) current ego frame
    lag = (timestamp[:, None] - memory.timestamp) / dt  # (B, H) float64 keyframes
    k = lag.round()
    in_time = memory.valid & (k >= 0) & (k < steps) & ((lag - k).abs() < 0.25)
    k = k.clamp(0, steps - 1).long()  # (B, H)
    t = torch.arange(steps, device=k.device)
    idx = (t + k[..., None]).clamp(max=steps - 1)  # (B, H, T)
    aligned = current.gather(2, idx[..., None].expand(-1, -1, -1, 2))  # (B, H, T, 2)
    return aligned, steps - k, in_time


def plan_distance(
    candidates: torch.Tensor, aligned: torch.Tensor, overlap: torch.Tensor, kind: Distance = "hausdorff"
) -> torch.Tensor:
    """Distance of every candidate (B, P, T, 2) to every aligned past plan (B, H, T, 2) over the first `overlap`
    (B, H) steps -> (B, P, H) metres. "hausdorff": symmetric Hausdorff of the two point sets (steps past the overlap
    are replaced by repeats of the last overlapping point, which leaves a point set unchanged); "euclidean": mean
    pointwise distance."""
    b, p, steps, _ = candidates.shape
    t = torch.arange(steps, device=candidates.device)
    if kind == "euclidean":
        inside = (t < overlap[..., None])[:, None]  # (B, 1, H, T)
        gap = (candidates[:, :, None] - aligned[:, None]).norm(dim=-1)  # (B, P, H, T)
        return (gap * inside).sum(-1) / overlap.clamp_min(1)[:, None]
    idx = torch.minimum(t, overlap[..., None] - 1).clamp_min(0)  # (B, H, T) repeat the last overlapping step
    past = aligned.gather(2, idx[..., None].expand(-1, -1, -1, 2))  # (B, H, T, 2)
    idx = idx[:, None, :, :, None].expand(b, p, -1, -1, 2)  # (B, P, H, T, 2)
    current = candidates[:, :, None].expand(-1, -1, idx.shape[2], -1, -1).gather(3, idx)  # (B, P, H, T, 2)
    return geometry.hausdorff(current, past[:, None])  # (B, P, H)


class RiskConsistentEquilibrium(nn.Module):
    """Fuses the history of chosen plans into the current candidates (`forward`); `consistency` is the optional
    term of the mode choice.

    Args:
        cfg: RCES's settings.
        embed_dim: channels C of the plan queries.
    """

    def __init__(self, cfg: RCESConfig, embed_dim: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.embed_dim = c = embed_dim
        self.history_proj = nn.Linear(c, c)
        self.gate = nn.Linear(2 * c, c)
        # Zero-initialised, so the fused history h_p is 0 and RCES starts as the baseline (identity at step 0);
        # the gradient into history_proj is match * gate * sum_h w_ph q_h, not 0, so it learns from step 1.
        nn.init.zeros_(self.history_proj.weight)
        nn.init.zeros_(self.history_proj.bias)

    def empty_memory(self, batch: int, steps: int, device: torch.device | str = "cpu") -> PlanMemory:
        return PlanMemory.empty(batch, self.cfg.history, steps, self.embed_dim, device)

    def history_distance(
        self,
        memory: PlanMemory,
        plan_traj: torch.Tensor,
        command: torch.Tensor,
        ego_pose: torch.Tensor,
        timestamp: torch.Tensor,
        is_first: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Distances (B, P, H) from every candidate to every past plan, and which past plans may be used (B, H):
        valid, in time, not in a new scene, made under the current command (the gate)."""
        memory.validate()
        if memory.plans.shape[0] != plan_traj.shape[0] or memory.plans.shape[2] != plan_traj.shape[2]:
            raise ValueError(
                f"RCES: memory plans {tuple(memory.plans.shape)} do not fit plan_traj "
                f"{tuple(plan_traj.shape)} (batch and steps must agree)"
            )
        aligned, overlap, in_time = aligned_history(memory, ego_pose, timestamp, self.cfg.dt)
        traj = plan_traj.detach() if self.cfg.detach_distance else plan_traj
        dist = plan_distance(traj, aligned.to(traj.dtype), overlap, self.cfg.distance)  # (B, P, H)
        usable = in_time & ~is_first[:, None] & (memory.command == command[:, None])  # (B, H)
        return dist, usable

    def forward(
        self,
        plan_query: torch.Tensor,
        plan_traj: torch.Tensor,
        command: torch.Tensor,
        ego_pose: torch.Tensor,
        timestamp: torch.Tensor,
        memory: PlanMemory | None,
        is_first: torch.Tensor,
    ) -> torch.Tensor:
        """Fuse the history into the candidates: plan_query (B, P, C), plan_traj (B, P, T, 2) ego frame (the plans
        the queries decode to, matched against the history), command (B,) int64, ego_pose (B, 3) global, timestamp
        (B,) float64 s, memory, is_first (B,) bool -> plan_query' (B, P, C)."""
        if memory is None:
            return plan_query
        dist, usable = self.history_distance(memory, plan_traj, command, ego_pose, timestamp, is_first)
        usable = usable[:, None, :].expand_as(dist)  # (B, P, H)
        has = usable.any(-1)  # (B, P)
        closest = dist.masked_fill(~usable, torch.inf).amin(-1)  # (B, P), inf where no history
        weights = masked_softmax(-dist / self.cfg.temperature, usable)  # (B, P, H)
        past = weights @ memory.queries.to(plan_query.dtype)  # (B, P, H) @ (B, H, C) -> (B, P, C)
        past = self.history_proj(past)
        gate = torch.sigmoid(self.gate(torch.cat([plan_query, past], -1)))  # (B, P, C)
        match = torch.exp(-closest.masked_fill(~has, 0.0) / self.cfg.temperature)  # (B, P)
        fused = plan_query + match[..., None] * gate * past
        return torch.where(has[..., None], fused, plan_query)

    def consistency(
        self,
        plan_traj: torch.Tensor,
        plan_score: torch.Tensor,
        command: torch.Tensor,
        ego_pose: torch.Tensor,
        timestamp: torch.Tensor,
        memory: PlanMemory | None,
        is_first: torch.Tensor,
    ) -> torch.Tensor:
        """The consistency term (B, P) added to the logits when choosing a mode (<= 0; zeros without usable
        history or with consistency_weight 0, the default).

        plan_traj (B, P, T, 2) and plan_score (B, P) are the plans and logits the choice is made from: the ones
        re-read from the fused queries. With d_p = min_h d_ph over the usable history:
        "metres": -weight * d_p (metres into logits; the old default, weight 1.0);
        "logit_spread": -weight * (max_p s - min_p s) * (d_p - min_p d) / (max_p d - min_p d) per sample (the
        farthest candidate loses weight x the logits' spread; 0 when every candidate is equally far).
        """
        zeros = torch.zeros_like(plan_score)
        if memory is None or self.cfg.consistency_weight == 0.0:
            return zeros
        dist, usable = self.history_distance(memory, plan_traj, command, ego_pose, timestamp, is_first)
        has = usable.any(-1)  # (B,) the gate and the history are per slot, the same for every candidate
        closest = dist.masked_fill(~usable[:, None, :], torch.inf).amin(-1)  # (B, P)
        closest = torch.where(has[:, None], closest, torch.zeros_like(closest)).to(plan_score.dtype)
        if self.cfg.consistency_scale == "logit_spread":
            score = plan_score.detach()
            spread = score.amax(-1, keepdim=True) - score.amin(-1, keepdim=True)  # (B, 1)
            closest = minmax_normalise(closest, torch.ones_like(closest, dtype=torch.bool)) * spread
        return torch.where(has[:, None], -self.cfg.consistency_weight * closest, zeros)

    def update(
        self,
        memory: PlanMemory | None,
        chosen_traj: torch.Tensor,
        chosen_query: torch.Tensor,
        command: torch.Tensor,
        ego_pose: torch.Tensor,
        timestamp: torch.Tensor,
        is_first: torch.Tensor,
    ) -> PlanMemory:
        """Push the chosen plan (B, T, 2) and query (B, C) of this keyframe; returns the new (detached) memory.

        Per slot: a new scene (is_first) or a changed command empties the old entries first; then the newest entry
        goes to h = 0 and the oldest falls out.
        """
        b, steps, _ = chosen_traj.shape
        if memory is None:
            memory = PlanMemory.empty(
                b, self.cfg.history, steps, chosen_query.shape[-1], chosen_traj.device, chosen_traj.dtype
            )
        memory.validate()
        keep = memory.valid & ~is_first[:, None] & (memory.command == command[:, None])  # (B, H)
        new = PlanMemory(
            plans=chosen_traj[:, None],  # (B, 1, T, 2)
            queries=chosen_query[:, None],  # (B, 1, C)
            command=command[:, None].long(),
            ego_pose=ego_pose[:, None].to(memory.ego_pose.dtype),
            timestamp=timestamp[:, None].to(torch.float64),
            valid=torch.ones_like(keep[:, :1]),
        )
        old = dataclasses.replace(memory, valid=keep)
        shifted = {
            f.name: torch.cat([getattr(new, f.name).to(getattr(old, f.name).dtype), getattr(old, f.name)[:, :-1]], 1)
            for f in dataclasses.fields(PlanMemory)
        }
        return PlanMemory(**shifted).detach()
