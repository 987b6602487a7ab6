"""SPA: the Strategic Payload Adapter (paper section "Strategic Payload Adapter", its one equation).

    C     = SelfAttention([M_ego; F_det (top-K by score); F_map (top-K' by score)])
    T_bar = Decoder(CrossAttention(Q = Linear(T_p), K = C)) + T_p

The ego-motion token M_ego encodes the ego status (speed, yaw rate, acceleration ... : whatever vector the planner
passes, `ego_dim` numbers). Each k-means template T_p (SPA runs first and refines the 18 plan
templates) is flattened and projected into a query; the queries attend to the scene sequence; the decoder MLP predicts
per-step displacement offsets, accumulated with a cumulative sum (SparseDrive's per-step offset
convention) and added to the template. The decoder's last layer is zero-initialised, so at initialisation
T_bar = T_p exactly and training starts from the templates.

The ego token is always present, so the scene sequence is never empty (zero agents and zero map elements are fine).
"""

from __future__ import annotations

import enum

import torch
from torch import nn

from gamead.config import SPAConfig
from gamead.geometry import append_zeros, top_k_indices
from gamead.types import EGO_STATUS_DIM


class TokenType(enum.IntEnum):
    """Rows of the token-type embedding added to the scene sequence."""

    EGO = 0
    AGENT = 1
    MAP = 2


def top_k_tokens(
    feat: torch.Tensor, score: torch.Tensor, mask: torch.Tensor, k: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """The min(k, N) highest-scoring valid tokens: feat (B, N, C), score (B, N), mask (B, N) -> (B, K, C), (B, K).

    Padded tokens rank below every real one; when fewer than k are real, the extra slots come back masked out.
    """
    if torch.onnx.is_in_onnx_export():  # always k tokens, whatever N (geometry.append_zeros)
        feat, score, mask = append_zeros(feat, k), append_zeros(score, k), append_zeros(mask, k)
    k = min(k, feat.shape[1])
    ranked = score.detach().masked_fill(~mask, -torch.inf)  # (B, N)
    idx = top_k_indices(ranked, k)  # (B, K)
    picked = feat.gather(1, idx[..., None].expand(-1, -1, feat.shape[-1]))  # (B, K, C)
    return picked, mask.gather(1, idx)  # (B, K, C), (B, K)


class _Block(nn.Module):
    """Post-norm attention block: x = LN(x + Attn(x, ctx)); x = LN(x + FFN(x))."""

    def __init__(self, d: int, num_heads: int, ffn_dim: int, dropout: float) -> None:
        super().__init__()
        self.attn = nn.MultiheadAttention(d, num_heads, dropout=dropout, batch_first=True)
        self.norm1 = nn.LayerNorm(d)
        self.ffn = nn.Sequential(nn.Linear(d, ffn_dim), nn.ReLU(), nn.Dropout(dropout), nn.Linear(ffn_dim, d))
        self.norm2 = nn.LayerNorm(d)

    def forward(self, x: torch.Tensor, ctx: torch.Tensor, ctx_mask: torch.Tensor) -> torch.Tensor:
        """x (B, Q, D) attends to ctx (B, S, D) where ctx_mask (B, S) is True; every row needs one True entry."""
        out, _ = self.attn(x, ctx, ctx, key_padding_mask=~ctx_mask, need_weights=False)
        x = self.norm1(x + out)
        return self.norm2(x + self.ffn(x))


class StrategicPayloadAdapter(nn.Module):
    """Scene-conditioned refinement of the plan templates (residual on the templates, identity at init).

    Args:
        cfg: SPA's settings (tokens kept, layers).
        embed_dim: channels D of every token (agent and map features must have it).
        num_heads: attention heads.
        ffn_dim: hidden channels of every FFN and of the decoder MLP.
        steps: template steps T (6 for the 3 s plan).
        dropout: dropout in attention and FFNs (training only).
        ego_dim: length E of the ego-motion vector (10 for SparseDrive's ego status).
    """

    def __init__(
        self,
        cfg: SPAConfig,
        embed_dim: int,
        num_heads: int,
        ffn_dim: int,
        steps: int,
        dropout: float = 0.0,
        ego_dim: int = EGO_STATUS_DIM,
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.embed_dim, self.steps, self.ego_dim = embed_dim, steps, ego_dim
        d = embed_dim
        self.ego_encoder = nn.Sequential(nn.Linear(ego_dim, d), nn.ReLU(), nn.Linear(d, d), nn.LayerNorm(d))
        self.type_embed = nn.Embedding(len(TokenType), d)
        self.scene_layers = nn.ModuleList(_Block(d, num_heads, ffn_dim, dropout) for _ in range(cfg.num_layers))
        self.query_proj = nn.Linear(steps * 2, d)
        self.cross_layers = nn.ModuleList(_Block(d, num_heads, ffn_dim, dropout) for _ in range(cfg.num_layers))
        hidden, out = nn.Linear(d, ffn_dim), nn.Linear(ffn_dim, steps * 2)
        self.decoder = nn.Sequential(hidden, nn.ReLU(), out)
        nn.init.zeros_(out.weight)
        nn.init.zeros_(out.bias)

    def forward(
        self,
        templates: torch.Tensor,
        ego_motion: torch.Tensor,
        agent_feat: torch.Tensor,
        agent_score: torch.Tensor,
        agent_mask: torch.Tensor,
        map_feat: torch.Tensor,
        map_score: torch.Tensor,
        map_mask: torch.Tensor,
    ) -> torch.Tensor:
        """Refine templates (B, P, T, 2) (ego frame, metres) -> (B, P, T, 2).

        Args:
            templates: (B, P, T, 2) plan templates (k-means anchors), steps 1..T.
            ego_motion: (B, E) ego-motion vector (e.g. the 10-d ego status: speed, yaw rate, acceleration).
            agent_feat, agent_score, agent_mask: (B, N, D), (B, N), (B, N) bool agent tokens, their ranking score
                (e.g. detection confidence) and real-entry mask.
            map_feat, map_score, map_mask: (B, K, D), (B, K), (B, K) bool map tokens likewise.
        """
        self._check(templates, ego_motion, agent_feat, agent_mask, map_feat, map_mask)
        scene, scene_mask = self._scene(ego_motion, agent_feat, agent_score, agent_mask, map_feat, map_score, map_mask)
        b, p, t, _ = templates.shape
        x = self.query_proj(templates.reshape(b, p, t * 2))  # (B, P, D)
        for layer in self.cross_layers:
            x = layer(x, scene, scene_mask)
        steps = self.decoder(x).reshape(b, p, t, 2)  # (B, P, T, 2) per-step displacement offsets
        return templates + steps.cumsum(-2)

    def _scene(
        self,
        ego_motion: torch.Tensor,
        agent_feat: torch.Tensor,
        agent_score: torch.Tensor,
        agent_mask: torch.Tensor,
        map_feat: torch.Tensor,
        map_score: torch.Tensor,
        map_mask: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The scene sequence [ego; top-K agents; top-K' map] after self-attention -> (B, S, D), mask (B, S)."""
        ego = self.ego_encoder(ego_motion)[:, None] + self.type_embed.weight[TokenType.EGO]  # (B, 1, D)
        agents, a_mask = top_k_tokens(agent_feat, agent_score, agent_mask, self.cfg.top_k_agents)  # (B, K, D)
        lanes, m_mask = top_k_tokens(map_feat, map_score, map_mask, self.cfg.top_k_map)  # (B, K', D)
        agents = agents + self.type_embed.weight[TokenType.AGENT]
        lanes = lanes + self.type_embed.weight[TokenType.MAP]
        scene = torch.cat([ego, agents, lanes], 1)  # (B, S, D)
        ego_mask = agent_mask.new_ones(ego.shape[0], 1)  # (B, 1) the ego token is always real
        scene_mask = torch.cat([ego_mask, a_mask, m_mask], 1)  # (B, S)
        for layer in self.scene_layers:
            scene = layer(scene, scene, scene_mask)
        return scene, scene_mask

    def _check(
        self,
        templates: torch.Tensor,
        ego_motion: torch.Tensor,
        agent_feat: torch.Tensor,
        agent_mask: torch.Tensor,
        map_feat: torch.Tensor,
        map_mask: torch.Tensor,
    ) -> None:
        b = templates.shape[0]
        if templates.dim() != 4 or templates.shape[2:] != (self.steps, 2):
            raise ValueError(f"SPA: templates must be (B, P, {self.steps}, 2), got {tuple(templates.shape)}")
        if ego_motion.shape != (b, self.ego_dim):
            raise ValueError(
                f"SPA: ego_motion must be (B, {self.ego_dim}) = ({b}, {self.ego_dim}), got {tuple(ego_motion.shape)}"
            )
        for name, feat, mask in (("agent", agent_feat, agent_mask), ("map", map_feat, map_mask)):
            if feat.dim() != 3 or feat.shape[0] != b or feat.shape[2] != self.embed_dim:
                raise ValueError(f"SPA: {name}_feat must be (B, N, {self.embed_dim}), got {tuple(feat.shape)}")
            if mask.dtype != torch.bool or mask.shape != feat.shape[:2]:
                raise ValueError(
                    f"SPA: {name}_mask must be bool {tuple(feat.shape[:2])}, got {mask.dtype} {tuple(mask.shape)}"
                )
