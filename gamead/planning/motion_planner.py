"""The SparseDrive-style motion and planning head that composes SPA, MRSA and RCES.

SparseDrive's motion and planning head, with GameAD's modules where the paper's Method places them:

1. Queries. One query per agent (its token) and one per plan mode: Q_P (B, P, C) = ego feature + embedding of plan
   mode p's trajectory (P = 3 commands x 6 modes), from the first layer on. Mode queries of the agents come
   from the k-means motion anchors (6 per class x 12 steps in the agent's own frame); the plan trajectories from the
   k-means planning anchors (6 per command), refined by SPA into scene-conditioned anchors when SPA is on.
2. L layers of: temporal attention (agent queries: each to its own instance queue only; plan queries: to the ego's
   own history only, the previous frame's chosen plan query; both carried in an explicit `PlannerMemory`),
   agent-agent attention (keys: the most confident agents + the ego), plan-agent attention (MRSA with the minimax
   risk matrix of the current plan and motion estimates when on; plain cross-attention to every agent when off),
   agent-map attention (the nearest map elements), FFN, each with a residual and LayerNorm; then a refine into motion
   offsets (B, N, A, 12, 2) -> cumsum, motion scores, plan offsets (B, P, 6, 2) -> cumsum, plan scores.

   The instance queue (SparseDrive's): each agent's own final agent queries of the last
   `PlannerConfig.temporal_queue` frames (4), found by track id (`agent_history`, one vectorised match of the
   current ids against the memory's), entered only by real, tracked agents with confidence > `queue_confidence`
   (0.2). Keys are the queued features plus the embedding of where the agent was, moved into the current ego frame
   by the ego motion; values the queued features. The ego feature is not a key for agents ("to own history"): the
   ego's history is the plan queries'. An agent seen for the first time (or never confident) has an empty queue and
   its temporal attention adds exactly 0 (`MaskedAttention` alone would return its learned null key's value).
   Track ids: object mode, the record's (stable over a scene); camera mode, the detection instance bank's (an
   instance keeps its id while the bank propagates it, new ids count up per slot until `is_first`; -1 below
   `InstanceBankConfig.track_threshold`, never queued).
3. RCES after the layers (when on): history plan queries fused into the matching candidates; the final plan is
   re-read from the stabilised queries (and an optional consistency term, off by default, steers the choice).
4. Post-processing (plan_selection.py): the GT command's 6 modes, collision-aware rescoring (an ego box 4.08 x
   1.73 m x 1.1 placed 0.5 m ahead of each waypoint along its heading, against agents with confidence >= 0.5 along
   their most likely motion; a colliding mode gets -999 unless every mode collides), the best-scoring mode is the
   chosen plan.

Temporal state goes in and comes out: `outputs, memory = planner(tokens, batch, memory)`; a slot whose
`batch.is_first` is True starts from empty memory.
"""

from __future__ import annotations

import dataclasses
from typing import cast

import torch
from torch import nn

from gamead import geometry
from gamead.config import MRSAConfig, PlannerConfig, RCESConfig, SPAConfig
from gamead.outputs import LayerPrediction, ObjectTokens, PlanMemory, PlannerMemory, PlannerOutput
from gamead.planning.equilibrium import RiskConsistentEquilibrium
from gamead.planning.payload_adapter import StrategicPayloadAdapter
from gamead.planning.plan_selection import NUM_COMMANDS, agent_pose, select_plan
from gamead.planning.risk import risk_matrix
from gamead.planning.sparse_attention import MinimaxRiskSparseAttention, PlainCrossAttention
from gamead.types import EGO_STATUS_DIM, HISTORY_STEPS, KEYFRAME_DT, Batch, EgoStatusIndex

POSITION_SCALE = 50.0
"""Metres mapped to 1.0 before position embeddings."""


# --- building blocks ----------------------------------------------------------------------------------------------


def mlp(inp: int, hidden: int, out: int, layers: int = 2) -> nn.Sequential:
    """Linear-ReLU-LayerNorm blocks and a final Linear."""
    mods: list[nn.Module] = []
    width = inp
    for _ in range(layers - 1):
        mods += [nn.Linear(width, hidden), nn.ReLU(), nn.LayerNorm(hidden)]
        width = hidden
    mods.append(nn.Linear(width, out))
    return nn.Sequential(*mods)


class MaskedAttention(nn.Module):
    """Multi-head cross-attention with a learned null key, so zero valid keys (no agents, no map) give no NaN."""

    def __init__(self, dim: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.null = nn.Parameter(torch.zeros(1, 1, dim))

    def forward(
        self, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor, key_mask: torch.Tensor
    ) -> torch.Tensor:
        """query (B, Q, C), key/value (B, K, C), key_mask (B, K) bool True = attend -> (B, Q, C)."""
        b = query.shape[0]
        null = self.null.expand(b, 1, -1)  # (B, 1, C)
        key = torch.cat([null, key], 1)  # (B, K + 1, C)
        value = torch.cat([null, value], 1)
        ignore = torch.cat([key_mask.new_zeros(b, 1), ~key_mask], 1)  # (B, K + 1)
        out, _ = self.attn(query, key, value, key_padding_mask=ignore, need_weights=False)
        return out


class ResidualNorm(nn.Module):
    """x + sublayer output, then LayerNorm."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
        return self.norm(x + delta)


def build_plan_attention(cfg: PlannerConfig, mrsa: MRSAConfig | None) -> nn.Module:
    """MRSA when it is on, else plain cross-attention over every agent (the SparseDrive baseline)."""
    if mrsa is None:
        return PlainCrossAttention(cfg.embed_dim, cfg.num_heads, cfg.ffn_dim, cfg.dropout)
    return MinimaxRiskSparseAttention(mrsa, cfg.embed_dim, cfg.num_heads, cfg.ffn_dim, cfg.dropout)


def topk_mask(score: torch.Tensor, mask: torch.Tensor, k: int) -> torch.Tensor:
    """(B, N) bool: the `k` highest-scoring valid entries of each row (all valid ones when fewer)."""
    if torch.onnx.is_in_onnx_export():  # one branch for any N (geometry.append_zeros)
        n = score.shape[1]
        padded = _topk_mask(geometry.append_zeros(score, k), geometry.append_zeros(mask, k), k)
        return padded[:, :n]
    return _topk_mask(score, mask, k)


def _topk_mask(score: torch.Tensor, mask: torch.Tensor, k: int) -> torch.Tensor:
    n = score.shape[1]
    if n <= k:
        return mask
    masked = torch.where(mask, score, torch.full_like(score, -torch.inf))
    idx = geometry.top_k_indices(masked, k, dim=1)  # (B, k)
    keep = torch.zeros_like(mask).scatter(1, idx, torch.ones_like(idx, dtype=torch.bool))  # tensor src: traceable
    return keep & mask


# --- one planner layer --------------------------------------------------------------------------------------------


class PlannerLayer(nn.Module):
    """Temporal, agent-agent, plan-agent (MRSA / plain), agent-map attention and FFNs, each residual + LayerNorm."""

    def __init__(self, cfg: PlannerConfig, mrsa: MRSAConfig | None) -> None:
        super().__init__()
        c, h, d = cfg.embed_dim, cfg.num_heads, cfg.dropout
        self.agent_temporal = MaskedAttention(c, h, d)
        self.plan_temporal = MaskedAttention(c, h, d)
        self.agent_agent = MaskedAttention(c, h, d)
        self.plan_agent = build_plan_attention(cfg, mrsa)
        self.agent_map = MaskedAttention(c, h, d)
        self.plan_map = MaskedAttention(c, h, d)
        self.agent_ffn = mlp(c, cfg.ffn_dim, c)
        self.plan_ffn = mlp(c, cfg.ffn_dim, c)
        self.agent_norms = nn.ModuleList([ResidualNorm(c) for _ in range(4)])
        self.plan_norms = nn.ModuleList([ResidualNorm(c) for _ in range(3)])

    def forward(self, state: _LayerInputs) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> (agent queries (B, N, C), plan queries (B, P, C), attention (B, P, N))."""
        s = state
        a, p = s.agent_q, s.plan_q
        an, pn = self.agent_norms, self.plan_norms
        a = an[0](a, self._own_history(a + s.agent_pe, s.history_key, s.history))
        ego_kv = s.memory.ego_feat[:, None]  # (B, 1, C) the ego's own history (SparseDrive's rule)
        p = pn[0](p, self.plan_temporal(p, ego_kv, ego_kv, s.memory.ego_valid[:, None]))
        keys = torch.cat([a + s.agent_pe, s.ego_tok[:, None]], 1)  # (B, N + 1, C)
        values = torch.cat([a, s.ego_tok[:, None]], 1)
        key_mask = torch.cat([s.agent_key_mask, s.agent_key_mask.new_ones(a.shape[0], 1)], 1)
        a = an[1](a, self.agent_agent(a + s.agent_pe, keys, values, key_mask))
        p, attn = self.plan_agent(p, a + s.agent_pe, a, s.risk, s.agent_mask)  # residual + norm + FFN inside
        map_keys = s.map_feat + s.map_pe
        a = an[2](a, self.agent_map(a + s.agent_pe, map_keys, s.map_feat, s.map_key_mask))
        p = pn[1](p, self.plan_map(p, map_keys, s.map_feat, s.map_key_mask))
        a = an[3](a, self.agent_ffn(a))
        p = pn[2](p, self.plan_ffn(p))
        return a * s.agent_mask[..., None], p, attn

    def _own_history(self, query: torch.Tensor, key: torch.Tensor, history: AgentHistory) -> torch.Tensor:
        """Each agent query (B, N, C) attends to its own queue only (keys (B, N, L, C), values history.feat) ->
        (B, N, C), exactly 0 where the queue is empty."""
        b, n, q, c = history.feat.shape
        if n == 0:  # no agent: nn.MultiheadAttention refuses an empty batch of B * N = 0 sequences
            return torch.zeros_like(query)
        out = self.agent_temporal(
            query.reshape(b * n, 1, c),
            key.reshape(b * n, q, c),
            history.feat.reshape(b * n, q, c),
            history.valid.reshape(b * n, q),
        ).reshape(b, n, c)  # (B * N, 1, C) -> (B, N, C)
        return torch.where(history.valid.any(-1, keepdim=True), out, torch.zeros_like(out))


@dataclasses.dataclass
class AgentHistory:
    """Each current agent's own instance queue (module docstring, point 2), newest first.

    Attributes:
        feat: (B, N, L, C) its queued agent queries (the attention's values).
        pos: (B, N, L, 2) where it was (m), in the current ego frame.
        valid: (B, N, L) bool; all False for an agent seen for the first time.
    """

    feat: torch.Tensor
    pos: torch.Tensor
    valid: torch.Tensor


def agent_history(memory: PlannerMemory, track_id: torch.Tensor, ego_pose: torch.Tensor) -> AgentHistory:
    """The queue of each current agent: the memory's entries of the agent with the same track id.

    track_id (B, N) int64 of the current agents (-1: none, matches nothing); ego_pose (B, 3) the current global ego
    pose, which moves the queued positions into the current ego frame. Ids are unique within a slot's frame.
    """
    b = track_id.shape[0]
    none = memory.track_id.new_full((b, 1), -1)
    ids = torch.cat([none, memory.track_id], 1)  # (B, 1 + N'), column 0 = "no match", an empty queue
    same = (track_id[:, :, None] == ids[:, None, :]) & (track_id[:, :, None] >= 0)  # (B, N, 1 + N')
    row = same.long().argmax(-1)  # (B, N) the matching memory agent + 1, else 0 (argmax takes the first maximum)

    def pick(x: torch.Tensor) -> torch.Tensor:
        """x (B, N', L, D) -> (B, N, L, D) each current agent's row (zeros for no match)."""
        padded = torch.cat([x.new_zeros(b, 1, *x.shape[2:]), x], 1)  # (B, 1 + N', L, D)
        return padded.gather(1, row[:, :, None, None].expand(-1, -1, *x.shape[2:]))  # (B, N, L, D)

    motion = geometry.relative_pose(memory.ego_pose, ego_pose.to(memory.ego_pose.dtype))  # (B, 3) old frame in new
    pos = geometry.from_frame(pick(memory.queue_pos), motion[:, None, None])  # (B, N, L, 2)
    valid = pick(memory.queue_valid[..., None])[..., 0]  # (B, N, L)
    return AgentHistory(feat=pick(memory.queue_feat), pos=pos, valid=valid)


def push_history(
    history: AgentHistory,
    agent_q: torch.Tensor,
    tokens: ObjectTokens,
    queue_length: int,
    min_confidence: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The next frame's queues: this frame's agent queries (B, N, C) in front, the oldest dropped beyond queue_length.

    Only real, tracked agents with confidence > min_confidence enter (an entry of theirs that is not valid still takes
    its place, so position l is always l frames back). Returns (feat (B, N, L, C), pos (B, N, L, 2), valid (B, N, L)),
    detached, in the current ego frame.
    """
    enter = tokens.agent_mask & (tokens.agent_track_id >= 0) & (tokens.agent_confidence > min_confidence)  # (B, N)
    valid = torch.cat([enter[:, :, None], history.valid], 2)[:, :, :queue_length]  # (B, N, L)
    feat = torch.cat([agent_q.detach()[:, :, None], history.feat.to(agent_q.dtype)], 2)[:, :, :queue_length]
    pos = torch.cat([tokens.agent_pos.detach()[:, :, None], history.pos.to(tokens.agent_pos.dtype)], 2)
    keep = valid[..., None]  # (B, N, L, 1): zeros where invalid, so the state holds no stale values
    return feat * keep, pos[:, :, :queue_length] * keep, valid


@dataclasses.dataclass
class _LayerInputs:
    agent_q: torch.Tensor  # (B, N, C)
    plan_q: torch.Tensor  # (B, P, C)
    ego_tok: torch.Tensor  # (B, C)
    agent_pe: torch.Tensor  # (B, N, C)
    agent_mask: torch.Tensor  # (B, N)
    agent_key_mask: torch.Tensor  # (B, N)
    map_feat: torch.Tensor  # (B, K, C)
    map_pe: torch.Tensor  # (B, K, C)
    map_key_mask: torch.Tensor  # (B, K)
    memory: PlannerMemory
    history: AgentHistory  # each agent's own queue
    history_key: torch.Tensor  # (B, N, L, C) its keys: queued feature + embedding of the queued position
    risk: torch.Tensor  # (B, P, N)


class Refine(nn.Module):
    """Queries -> motion offsets (agent frame) -> cumsum -> ego frame, motion scores, plan offsets -> cumsum, scores."""

    def __init__(self, cfg: PlannerConfig) -> None:
        super().__init__()
        c = cfg.embed_dim
        self.cfg = cfg
        self.motion_reg = mlp(c, c, cfg.motion_steps * 2, 3)
        self.motion_cls = mlp(c, c, 1, 2)
        self.plan_reg = mlp(c, c, cfg.plan_steps * 2, 3)
        self.plan_cls = mlp(c, c, 1, 2)

    def forward(
        self, agent_mode_q: torch.Tensor, plan_q: torch.Tensor, agent_pos: torch.Tensor, agent_yaw: torch.Tensor
    ) -> LayerPrediction:
        """agent_mode_q (B, N, A, C), plan_q (B, P, C), agent pose (B, N, 2) + (B, N) -> LayerPrediction."""
        b, n, a, _ = agent_mode_q.shape
        local = self.motion_reg(agent_mode_q).view(b, n, a, self.cfg.motion_steps, 2).cumsum(-2)  # (B, N, A, T, 2)
        motion = geometry.from_frame(local, agent_pose(agent_pos, agent_yaw)[:, :, None, None])  # (B, N, A, T, 2)
        score = self.motion_cls(agent_mode_q).squeeze(-1)  # (B, N, A)
        return self.plan(plan_q, motion, score)

    def plan(self, plan_q: torch.Tensor, motion: torch.Tensor, motion_score: torch.Tensor) -> LayerPrediction:
        """The plan half only (plan_q (B, P, C)), with motion predictions passed through."""
        offsets = self.plan_reg(plan_q).view(plan_q.shape[0], plan_q.shape[1], self.cfg.plan_steps, 2)  # (B, P, T, 2)
        return LayerPrediction(
            motion=motion,
            motion_score=motion_score,
            plan=offsets.cumsum(-2),
            plan_offsets=offsets,
            plan_score=self.plan_cls(plan_q).squeeze(-1),  # (B, P)
        )


def constant_velocity_motion(
    pos: torch.Tensor, velocity: torch.Tensor, steps: int, dt: float = KEYFRAME_DT
) -> torch.Tensor:
    """(B, N, 1, steps, 2) each agent's constant-velocity roll-out, one mode: pos (B, N, 2) + velocity (B, N, 2)
    m/s x dt x (t + 1), ego frame."""
    t = torch.arange(1, steps + 1, device=pos.device, dtype=pos.dtype) * dt  # (T,)
    return (pos[:, :, None] + velocity[:, :, None] * t[:, None])[:, :, None]  # (B, N, 1, T, 2)


def ego_motion_from_history(batch: Batch) -> torch.Tensor:
    """(B, 10) ego status in EgoStatusIndex layout derived from the ego history alone (velocity, yaw rate).

    The current position is the origin; the newest history point (index -1) is 0.5 s earlier. Used when the model is
    not given the recorded ego status (the paper's fair-comparison setting).
    """
    hist, valid = batch.ego_history, batch.ego_history_mask  # (B, H, 2), (B, H)
    out = hist.new_zeros(hist.shape[0], EGO_STATUS_DIM)
    vel = -hist[:, -1] / KEYFRAME_DT  # (B, 2)
    has = valid[:, -1:].float()
    out[:, EgoStatusIndex.VEL_X] = vel[:, 0] * has[:, 0]
    out[:, EgoStatusIndex.VEL_Y] = vel[:, 1] * has[:, 0]
    prev = hist[:, -1] - hist[:, -2]  # (B, 2) displacement one step earlier
    both = (valid[:, -1] & valid[:, -2]).float()
    turn = geometry.wrap_angle(torch.atan2(-hist[:, -1, 1], -hist[:, -1, 0]) - torch.atan2(prev[:, 1], prev[:, 0]))
    moving = ((prev.norm(dim=-1) > 0.1) & (hist[:, -1].norm(dim=-1) > 0.1)).float()
    out[:, EgoStatusIndex.RATE_Z] = turn / KEYFRAME_DT * both * moving
    return out


# --- the head -----------------------------------------------------------------------------------------------------


class MotionPlanner(nn.Module):
    """The motion + planning head (module docstring). `forward(tokens, batch, memory) -> (PlannerOutput, memory)`.

    Args:
        cfg: head settings (its widths are SPA's, MRSA's and RCES's too).
        motion_anchors: (classes, A, Tm, 2) k-means agent futures in the agent's own frame.
        plan_anchors: (commands, modes, Tp, 2) k-means ego futures per Command, ego frame.
        spa, mrsa, rces: the GameAD modules' settings, None for a module that is off (all None: SparseDrive's head).
    """

    motion_anchors: torch.Tensor  # buffer (classes, A, Tm, 2)
    plan_anchors: torch.Tensor  # buffer (commands, modes, Tp, 2)

    def __init__(
        self,
        cfg: PlannerConfig,
        motion_anchors: torch.Tensor,
        plan_anchors: torch.Tensor,
        *,
        spa: SPAConfig | None,
        mrsa: MRSAConfig | None,
        rces: RCESConfig | None,
    ) -> None:
        super().__init__()
        _check_anchors(cfg, motion_anchors, plan_anchors)
        self.cfg = cfg
        c = cfg.embed_dim
        self.register_buffer("motion_anchors", motion_anchors.float().clone())
        self.register_buffer("plan_anchors", plan_anchors.float().clone())
        ego_in = HISTORY_STEPS * 3 + (EGO_STATUS_DIM if cfg.use_ego_status else 0)
        self.ego_encoder = mlp(ego_in, c, c)
        self.ego_embed = nn.Parameter(torch.zeros(c))
        self.pos_embed = mlp(2, c, c)
        self.plan_mode_embed = mlp(cfg.plan_steps * 2, c, c)
        self.motion_mode_embed = mlp(cfg.motion_steps * 2, c, c)
        self.layers = nn.ModuleList([PlannerLayer(cfg, mrsa) for _ in range(cfg.num_layers)])
        self.refines = nn.ModuleList([Refine(cfg) for _ in range(cfg.num_layers)])
        self.ego_status_head = mlp(c, c, EGO_STATUS_DIM)
        self.spa: StrategicPayloadAdapter | None = None
        if spa is not None:
            self.spa = StrategicPayloadAdapter(spa, c, cfg.num_heads, cfg.ffn_dim, cfg.plan_steps, cfg.dropout)
        self.rces = None if rces is None else RiskConsistentEquilibrium(rces, c)
        self.risk = None if mrsa is None else mrsa.risk  # MRSA's risk kernel (no risk matrix without MRSA)
        self.cv_motion = mrsa is not None and mrsa.cv_motion

    def empty_memory(self, batch_size: int, device: torch.device | str) -> PlannerMemory:
        memory = PlannerMemory.empty(batch_size, self.cfg.embed_dim, device, self.cfg.temporal_queue)
        if self.rces is not None:
            memory.plan = PlanMemory.empty(
                batch_size, self.rces.cfg.history, self.cfg.plan_steps, self.cfg.embed_dim, device
            )
        return memory

    def forward(
        self, tokens: ObjectTokens, batch: Batch, memory: PlannerMemory | None = None
    ) -> tuple[PlannerOutput, PlannerMemory]:
        b = batch.batch_size
        if memory is None:
            memory = self.empty_memory(b, tokens.agent_feat.device)
        memory = memory.reset(batch.is_first)
        ego_tok = self._ego_token(batch)  # (B, C)
        if tokens.ego_feat is not None:  # camera mode's image ego feature (SparseDrive's)
            ego_tok = ego_tok + tokens.ego_feat
        templates = self._templates(tokens, batch, b)  # (B, P, T, 2)
        plan_q = ego_tok[:, None] + self.plan_mode_embed(templates.flatten(-2) / 10.0)  # (B, P, C)
        inputs = self._layer_inputs(tokens, batch, ego_tok, plan_q, memory)
        mode_q = self.motion_mode_embed(self._agent_anchors(tokens).flatten(-2) / 10.0)  # (B, N, A, C)
        plan_est = templates.detach()
        motion_est = self._initial_motion(tokens)
        agent_q, layers = tokens.agent_feat, []
        attn: torch.Tensor | None = None
        risk: torch.Tensor | None = None
        for layer, refine in zip(self.layers, self.refines, strict=True):
            inputs.risk = risk = self._risk(plan_est, motion_est, tokens)
            agent_q, plan_q, attn = layer(dataclasses.replace(inputs, agent_q=agent_q, plan_q=plan_q))
            pred = refine(agent_q[:, :, None] + mode_q, plan_q, tokens.agent_pos, tokens.agent_yaw)
            layers.append(pred)
            plan_est, motion_est = pred.plan.detach(), pred.motion.detach()
        if attn is None or risk is None:
            raise ValueError("MotionPlanner: config.planner.num_layers must be >= 1, no planner layer ran")
        consistency = torch.zeros_like(layers[-1].plan_score)  # (B, P)
        if self.rces is not None:
            plan_q, layers[-1], consistency = self._stabilise(plan_q, layers[-1], batch, memory)
        out = self._post_process(layers, plan_q, templates, attn, risk, consistency, tokens, batch)
        return out, self._next_memory(inputs, agent_q, tokens, plan_q, out, batch)

    # -- pieces of forward --

    def _ego_token(self, batch: Batch) -> torch.Tensor:
        hist = batch.ego_history / 10.0 * batch.ego_history_mask[..., None]  # (B, H, 2)
        parts = [hist.flatten(1), batch.ego_history_mask.float()]  # (B, 2H), (B, H)
        if self.cfg.use_ego_status:
            parts.append(batch.ego_status)
        return self.ego_encoder(torch.cat(parts, -1)) + self.ego_embed  # (B, C)

    def _templates(self, tokens: ObjectTokens, batch: Batch, b: int) -> torch.Tensor:
        """The plan anchors (B, P, T, 2), refined by SPA when it is on."""
        templates = self.plan_anchors.flatten(0, 1)[None].expand(b, -1, -1, -1)  # (B, P, T, 2)
        if self.spa is None:
            return templates
        ego = batch.ego_status if self.cfg.use_ego_status else ego_motion_from_history(batch)
        return self.spa(
            templates,
            ego,
            tokens.agent_feat,
            _proximity_score(tokens.agent_pos, tokens.agent_confidence),
            tokens.agent_mask,
            tokens.map_feat,
            _proximity_score(tokens.map_centre, tokens.map_mask.float()),
            tokens.map_mask,
        )

    def _layer_inputs(
        self, tokens: ObjectTokens, batch: Batch, ego_tok: torch.Tensor, plan_q: torch.Tensor, memory: PlannerMemory
    ) -> _LayerInputs:
        found = agent_history(memory, tokens.agent_track_id, batch.ego_pose)
        history = dataclasses.replace(found, feat=found.feat.to(tokens.agent_feat.dtype))
        agent_score = _proximity_score(tokens.agent_pos, tokens.agent_confidence)
        map_score = _proximity_score(tokens.map_centre, tokens.map_mask.float())
        b, n = tokens.agent_mask.shape
        return _LayerInputs(
            agent_q=tokens.agent_feat,
            plan_q=plan_q,
            ego_tok=ego_tok,
            agent_pe=self.pos_embed(tokens.agent_pos / POSITION_SCALE),
            agent_mask=tokens.agent_mask,
            agent_key_mask=topk_mask(agent_score, tokens.agent_mask, self.cfg.max_agent_keys),
            map_feat=tokens.map_feat,
            map_pe=self.pos_embed(tokens.map_centre / POSITION_SCALE),
            map_key_mask=topk_mask(map_score, tokens.map_mask, self.cfg.max_map_keys),
            memory=memory,
            history=history,
            history_key=history.feat + self.pos_embed(history.pos / POSITION_SCALE),  # (B, N, L, C)
            risk=plan_q.new_zeros(b, plan_q.shape[1], n),
        )

    def _agent_anchors(self, tokens: ObjectTokens) -> torch.Tensor:
        """(B, N, A, Tm, 2) each agent's class motion anchors, in its own frame."""
        return self.motion_anchors[tokens.agent_class]  # (B, N, A, T, 2)

    def _anchor_motion(self, tokens: ObjectTokens) -> torch.Tensor:
        """(B, N, A, Tm, 2) the class motion anchors moved into the ego frame (the first risk matrix's motion)."""
        return geometry.from_frame(
            self._agent_anchors(tokens), agent_pose(tokens.agent_pos, tokens.agent_yaw)[:, :, None, None]
        )

    def _initial_motion(self, tokens: ObjectTokens) -> torch.Tensor:
        """The agents' motion layer 0's risk sees: constant-velocity roll-outs (B, N, 1, Tm, 2) with
        MRSAConfig.cv_motion, else the class motion anchors (B, N, A, Tm, 2)."""
        if self.cv_motion:
            return constant_velocity_motion(tokens.agent_pos, tokens.agent_velocity, self.cfg.motion_steps)
        return self._anchor_motion(tokens)

    def _risk(self, plan: torch.Tensor, motion: torch.Tensor, tokens: ObjectTokens) -> torch.Tensor:
        """(B, P, N) minimax risk of the current estimates (zeros, not computed, when MRSA is off)."""
        if self.risk is None:
            return plan.new_zeros(plan.shape[0], plan.shape[1], motion.shape[1])
        return risk_matrix(plan, motion, tokens.agent_pos, tokens.agent_confidence, tokens.agent_mask, self.risk)

    def _stabilise(
        self,
        plan_q: torch.Tensor,
        last: LayerPrediction,
        batch: Batch,
        memory: PlannerMemory,
    ) -> tuple[torch.Tensor, LayerPrediction, torch.Tensor]:
        """RCES: fuse history into the candidates and re-read the plan from the stabilised queries.

        Returns (queries (B, P, C), the re-read prediction, the consistency term (B, P) of the mode choice). The
        matching uses the plans before fusion; the consistency term the re-read plans the mode is chosen among. It is
        added only when choosing a mode, not to the supervised scores.
        """
        if self.rces is None:
            raise RuntimeError("MotionPlanner._stabilise: RCES is off (config.modules.rces is None)")
        args = (batch.command, batch.ego_pose, batch.timestamp, memory.plan, batch.is_first)
        fused = self.rces(plan_q, last.plan, *args)
        refine = cast(Refine, self.refines[-1])  # self.refines holds only Refine modules (__init__)
        pred = refine.plan(fused, last.motion, last.motion_score)
        return fused, pred, self.rces.consistency(pred.plan, pred.plan_score, *args).detach()

    def _post_process(
        self,
        layers: list[LayerPrediction],
        plan_q: torch.Tensor,
        templates: torch.Tensor,
        attn: torch.Tensor,
        risk: torch.Tensor,
        consistency: torch.Tensor,
        tokens: ObjectTokens,
        batch: Batch,
    ) -> PlannerOutput:
        final = layers[-1]
        plans, scores, index = select_plan(final, tokens, batch.command, self.cfg, consistency)
        chosen = plans.gather(1, index[:, None, None, None].expand(-1, 1, *plans.shape[2:]))[:, 0]  # (B, T, 2)
        return PlannerOutput(
            layers=layers,
            ego_status=self.ego_status_head(plan_q.mean(1)),
            templates=templates,
            command_plans=plans,
            command_scores=scores,
            chosen_index=batch.command * self.cfg.plan_modes + index,
            plan=chosen,
            attention=attn,
            risk=risk,
            refined_anchors=None if self.spa is None else templates,
        )

    def _next_memory(
        self,
        inputs: _LayerInputs,
        agent_q: torch.Tensor,
        tokens: ObjectTokens,
        plan_q: torch.Tensor,
        out: PlannerOutput,
        batch: Batch,
    ) -> PlannerMemory:
        memory, cfg = inputs.memory, self.cfg
        idx = out.chosen_index[:, None, None].expand(-1, 1, plan_q.shape[-1])  # (B, 1, C)
        chosen_q = plan_q.gather(1, idx)[:, 0].detach()  # (B, C)
        plan_memory = None
        if self.rces is not None:
            plan_memory = self.rces.update(
                memory.plan, out.plan.detach(), chosen_q, batch.command, batch.ego_pose, batch.timestamp,
                batch.is_first,
            )  # fmt: skip
        feat, pos, valid = push_history(inputs.history, agent_q, tokens, cfg.temporal_queue, cfg.queue_confidence)
        return PlannerMemory(
            queue_feat=feat,
            queue_pos=pos,
            queue_valid=valid,
            track_id=tokens.agent_track_id,
            ego_feat=chosen_q,
            ego_valid=torch.ones_like(memory.ego_valid),
            ego_pose=batch.ego_pose.detach().to(memory.ego_pose.dtype),
            plan=plan_memory,
        ).detach()


def _proximity_score(pos: torch.Tensor, confidence: torch.Tensor) -> torch.Tensor:
    """(B, N) ranking score for the top-K selections: confidence, preferring near entries (object mode has no score)."""
    return confidence / (1.0 + pos.norm(dim=-1) / 10.0)


def _check_anchors(cfg: PlannerConfig, motion: torch.Tensor, plan: torch.Tensor) -> None:
    if motion.dim() != 4 or tuple(motion.shape[1:]) != (cfg.motion_modes, cfg.motion_steps, 2):
        raise ValueError(
            f"anchors.motion: expected (classes, {cfg.motion_modes}, {cfg.motion_steps}, 2), got {tuple(motion.shape)}"
        )
    if tuple(plan.shape) != (NUM_COMMANDS, cfg.plan_modes, cfg.plan_steps, 2):
        raise ValueError(
            f"anchors.planning: expected ({NUM_COMMANDS}, {cfg.plan_modes}, {cfg.plan_steps}, 2), "
            f"got {tuple(plan.shape)}"
        )
