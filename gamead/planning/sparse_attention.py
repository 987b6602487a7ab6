"""MRSA: Minimax Risk-aware Sparse Attention (paper section "Minimax Risk-Aware Sparse Attention", stages 2 and 3).

Stage 2 (sparse game graph): for every plan mode p keep the M agents with the highest risk R_pk (risk.py), build the
sparse mask, normalise the kept risks into R_bar (`normalise_risk`, MRSAConfig.normalise). The default reading,
"per_mode", min-max normalises over each mode's kept agents: R_bar = (R - min) / (max - min), 0 when they are equal;
it stays the default until the issue-12 study chooses between it, "per_sample" (min-max over a sample's whole kept
modes x agents matrix, the other reading of the paper's "the resulting risk matrix is then normalized") and
"absolute" (no min-max).

Stage 3 (risk-aware sparse attention), per head:

    logits = Q K^T / sqrt(d_head) + beta * R_bar          (paper, logits_risk)
    alpha  = softmax(logits over the kept agents) V       (paper, alpha)
    Q_bar  = FFN(LayerNorm(alpha))                        (paper, Q_bar)

Where the residuals go (the paper's equations leave them out; we follow SparseDrive's attention / norm / FFN blocks,
whose attention and FFN both add their input back): x = LayerNorm(query + W_o alpha), Q_bar = x + FFN(x).

`PlainCrossAttention` is the same block without risk: every valid agent, no bias (the SparseDrive baseline). With
beta = 0 and top_m >= N, MRSA keeps every agent in its original order and equals it exactly (the paper's "special
case"), given the same weights; both classes share parameter names so a state dict moves between them.

`attention_mass_on_top_risk` is the core of the attention-dilution study (experiments/attention/).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from gamead.config import MRSAConfig
from gamead.geometry import append_zeros, top_k_indices


def _check_inputs(
    query: torch.Tensor, key: torch.Tensor, value: torch.Tensor, risk: torch.Tensor | None, key_mask: torch.Tensor
) -> None:
    b, p, c = query.shape
    n = key.shape[1]
    if key.shape != (b, n, c) or value.shape != (b, n, c):
        raise ValueError(
            f"attention: key/value must be (B, N, C) = ({b}, N, {c}), got {tuple(key.shape)}, {tuple(value.shape)}"
        )
    if key_mask.shape != (b, n) or key_mask.dtype != torch.bool:
        raise ValueError(
            f"attention: key_mask must be bool (B, N) = ({b}, {n}), got {key_mask.dtype} {tuple(key_mask.shape)}"
        )
    if risk is not None and risk.shape != (b, p, n):
        raise ValueError(f"attention: risk must be (B, P, N) = ({b}, {p}, {n}), got {tuple(risk.shape)}")


def masked_softmax(logits: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Softmax over the last axis restricted to `valid`; exactly 0 outside it, an all-zero row when none is valid.

    A finite fill value (not -inf) keeps rows without any valid entry free of NaN in values and gradients.
    """
    logits = logits.masked_fill(~valid, torch.finfo(logits.dtype).min)
    weights = logits.softmax(-1)
    return torch.where(valid, weights, torch.zeros_like(weights))


def minmax_normalise(risk: torch.Tensor, valid: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Min-max normalise risk (..., M) over its `valid` entries into [0, 1]; 0 where invalid or all equal."""
    if risk.shape[-1] == 0:
        return risk
    big = torch.finfo(risk.dtype).max
    lo = torch.where(valid, risk, torch.full_like(risk, big)).amin(-1, keepdim=True)
    hi = torch.where(valid, risk, torch.full_like(risk, -big)).amax(-1, keepdim=True)
    span = hi - lo
    spread = span > eps
    norm = (risk - torch.where(spread, lo, torch.zeros_like(lo))) / torch.where(spread, span, torch.ones_like(span))
    return torch.where(valid & spread, norm, torch.zeros_like(norm))


def normalise_risk(
    kept: torch.Tensor, valid: torch.Tensor, reading: str = "per_mode", eps: float = 1e-6
) -> torch.Tensor:
    """R_bar (B, P, M) of the kept risks kept (B, P, M) with validity valid (B, P, M); 0 where invalid.

    "per_mode": min-max over each (sample, mode) row; "per_sample": min-max over a sample's whole P x M matrix;
    "absolute": the risk unchanged (the kernel's [0, 1]).
    """
    if reading == "per_mode":
        return minmax_normalise(kept, valid, eps)
    if reading == "per_sample":
        b = kept.shape[0]
        return minmax_normalise(kept.reshape(b, -1), valid.reshape(b, -1), eps).view_as(kept)  # (B, P, M)
    if reading == "absolute":
        return torch.where(valid, kept, torch.zeros_like(kept))
    raise ValueError(f"normalise_risk: expected 'per_mode', 'per_sample' or 'absolute', got {reading!r}")


class _AttentionBlock(nn.Module):
    """Projections, output norm and FFN shared by MRSA and the plain baseline (same parameter names).

    Args:
        embed_dim: channels C of queries, keys and values.
        num_heads: attention heads G; embed_dim must divide by it.
        ffn_dim: hidden channels of the FFN.
        dropout: dropout on attention weights and in the FFN (training only).
    """

    def __init__(self, embed_dim: int, num_heads: int, ffn_dim: int, dropout: float = 0.0) -> None:
        super().__init__()
        if embed_dim % num_heads:
            raise ValueError(f"attention: embed_dim {embed_dim} must divide by num_heads {num_heads}")
        self.num_heads = num_heads
        c = embed_dim
        self.q_proj = nn.Linear(c, c)
        self.k_proj = nn.Linear(c, c)
        self.v_proj = nn.Linear(c, c)
        self.out_proj = nn.Linear(c, c)
        self.norm = nn.LayerNorm(c)
        self.ffn = nn.Sequential(nn.Linear(c, ffn_dim), nn.ReLU(), nn.Dropout(dropout), nn.Linear(ffn_dim, c))
        self.attn_drop = nn.Dropout(dropout)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        """(..., C) -> (..., G, C/G)."""
        g = self.num_heads
        return x.unflatten(-1, (g, x.shape[-1] // g))  # (..., G, C/G)

    def _finish(self, query: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
        """alpha (B, G, P, C/G) -> Q_bar (B, P, C): x = LayerNorm(query + W_o alpha), Q_bar = x + FFN(x)."""
        alpha = alpha.permute(0, 2, 1, 3).flatten(2)  # (B, P, C)
        x = self.norm(query + self.out_proj(alpha))
        return x + self.ffn(x)


class PlainCrossAttention(_AttentionBlock):
    """Multi-head cross-attention of plan queries to all valid agents (the SparseDrive baseline); ignores risk."""

    def forward(
        self,
        query: torch.Tensor,
        key: torch.Tensor,
        value: torch.Tensor,
        risk: torch.Tensor | None,
        key_mask: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """query (B, P, C), key/value (B, N, C), key_mask (B, N) -> (out (B, P, C), attn (B, P, N) head mean)."""
        _check_inputs(query, key, value, risk, key_mask)
        q = self._heads(self.q_proj(query)).transpose(1, 2)  # (B, G, P, C/G)
        k = self._heads(self.k_proj(key)).transpose(1, 2)  # (B, G, N, C/G)
        v = self._heads(self.v_proj(value)).transpose(1, 2)  # (B, G, N, C/G)
        logits = q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1])  # (B, G, P, N)
        weights = masked_softmax(logits, key_mask[:, None, None, :])  # (B, G, P, N)
        alpha = self.attn_drop(weights) @ v  # (B, G, P, C/G)
        return self._finish(query, alpha), weights.mean(1)


def select_top_m(risk: torch.Tensor, key_mask: torch.Tensor, top_m: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Top-M agents per plan mode by masked risk: indices (B, P, M') in ascending agent order and their validity.

    M' = min(top_m, N). Padded agents are never preferred to real ones; with fewer real agents than M the extra slots
    come back marked invalid. Sorting the kept indices keeps the agents' original order (exact baseline equality).
    """
    m = min(top_m, risk.shape[-1])
    masked = risk.masked_fill(~key_mask[:, None, :], -math.inf)  # (B, P, N)
    idx = top_k_indices(masked.detach(), m).sort(-1).values  # (B, P, M)
    valid = key_mask[:, None, :].expand_as(risk).gather(-1, idx)  # (B, P, M)
    return idx, valid


class MinimaxRiskSparseAttention(_AttentionBlock):
    """MRSA: each plan mode attends only to its top-M riskiest agents, with beta * normalised risk on the logits.

    Args:
        cfg: top_m, beta and the normalisation epsilon (its risk kernel is the planner's business).
        embed_dim, num_heads, ffn_dim, dropout: the widths of the block the plain baseline shares.
    """

    def __init__(self, cfg: MRSAConfig, embed_dim: int, num_heads: int, ffn_dim: int, dropout: float = 0.0) -> None:
        super().__init__(embed_dim, num_heads, ffn_dim, dropout)
        self.cfg = cfg

    def forward(
        self,
        query: torch.Tensor,
        key: torch.Tensor,
        value: torch.Tensor,
        risk: torch.Tensor,
        key_mask: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """query (B, P, C), key/value (B, N, C), risk (B, P, N), key_mask (B, N) bool -> (out (B, P, C),
        attn (B, P, N)): head-averaged weights, rows summing to 1 over the kept agents, exactly 0 elsewhere, all
        zero when a sample has no agents."""
        _check_inputs(query, key, value, risk, key_mask)
        if torch.onnx.is_in_onnx_export():  # one branch for any N (geometry.append_zeros)
            n, pad = key.shape[1], self.cfg.top_m
            key, value, risk = append_zeros(key, pad), append_zeros(value, pad), append_zeros(risk, pad, dim=-1)
            out, attn = self._attend(query, key, value, risk, append_zeros(key_mask, pad))
            return out, attn[..., :n]
        return self._attend(query, key, value, risk, key_mask)

    def _attend(
        self, query: torch.Tensor, key: torch.Tensor, value: torch.Tensor, risk: torch.Tensor, key_mask: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        idx, valid = select_top_m(risk, key_mask, self.cfg.top_m)  # (B, P, M)
        kept = risk.gather(-1, idx)  # (B, P, M)
        bias = self.cfg.beta * normalise_risk(kept, valid, self.cfg.normalise, self.cfg.norm_eps)  # (B, P, M)
        q = self._heads(self.q_proj(query)).transpose(1, 2)  # (B, G, P, C/G)
        if self._use_gather(idx, key.shape[1]):
            alpha, weights = self._attend_gathered(q, key, value, idx, valid, bias)
            attn = risk.new_zeros(risk.shape).scatter_add(-1, idx, weights.mean(1))  # (B, P, N)
        else:
            alpha, weights = self._attend_dense(q, key, value, idx, valid, bias)
            attn = weights.mean(1)  # (B, P, N)
        return self._finish(query, alpha), attn

    @staticmethod
    def _use_gather(idx: torch.Tensor, num_agents: int) -> bool:
        """Gather the kept agents when that means fewer rows (P * M < N, e.g. 900 agents) than using all of them."""
        return idx.shape[1] * idx.shape[2] < num_agents

    def _attend_gathered(
        self,
        q: torch.Tensor,
        key: torch.Tensor,
        value: torch.Tensor,
        idx: torch.Tensor,
        valid: torch.Tensor,
        bias: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Attention over the gathered kept agents -> (alpha (B, G, P, C/G), weights (B, G, P, M))."""
        k = self._gather_projected(key, idx, self.k_proj)  # (B, G, P, M, C/G)
        v = self._gather_projected(value, idx, self.v_proj)  # (B, G, P, M, C/G)
        logits = (q[..., None, :] @ k.transpose(-1, -2))[..., 0, :] / math.sqrt(q.shape[-1])  # (B, G, P, M)
        weights = masked_softmax(logits + bias[:, None], valid[:, None])  # (B, G, P, M)
        alpha = (self.attn_drop(weights)[..., None, :] @ v)[..., 0, :]  # (B, G, P, C/G)
        return alpha, weights

    def _attend_dense(
        self,
        q: torch.Tensor,
        key: torch.Tensor,
        value: torch.Tensor,
        idx: torch.Tensor,
        valid: torch.Tensor,
        bias: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The same attention over all N agents with the sparse mask scattered back -> (alpha, weights (B, G, P, N)).

        These are the baseline's operations plus a mask and a bias, so beta = 0 and M >= N reproduce it bit for bit.
        """
        b, p, n = q.shape[0], q.shape[2], key.shape[1]
        keep = torch.zeros(b, p, n, dtype=torch.bool, device=q.device).scatter(-1, idx, valid)  # (B, P, N)
        bias_full = bias.new_zeros(b, p, n).scatter(-1, idx, bias)  # (B, P, N)
        k = self._heads(self.k_proj(key)).transpose(1, 2)  # (B, G, N, C/G)
        v = self._heads(self.v_proj(value)).transpose(1, 2)  # (B, G, N, C/G)
        logits = q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1])  # (B, G, P, N)
        weights = masked_softmax(logits + bias_full[:, None], keep[:, None])  # (B, G, P, N)
        alpha = self.attn_drop(weights) @ v  # (B, G, P, C/G)
        return alpha, weights

    def _gather_projected(self, x: torch.Tensor, idx: torch.Tensor, proj: nn.Linear) -> torch.Tensor:
        """Gather the kept rows idx (B, P, M) of x (B, N, C), then project -> (B, G, P, M, C/G)."""
        b, p, m = idx.shape
        flat = idx.reshape(b, p * m, 1).expand(-1, -1, x.shape[-1])  # (B, P*M, C)
        rows = proj(x.gather(1, flat)).reshape(b, p, m, -1)  # (B, P, M, C)
        return self._heads(rows).permute(0, 3, 1, 2, 4)  # (B, G, P, M, C/G)


def attention_mass_on_top_risk(attn: torch.Tensor, risk: torch.Tensor, key_mask: torch.Tensor) -> torch.Tensor:
    """Attention mass each plan mode puts on its highest-risk valid agent (the attention-dilution measure).

    Args:
        attn: (B, P, N) attention weights (rows sum to 1 over the attended agents).
        risk: (B, P, N) risk matrix.
        key_mask: (B, N) bool, real agents.

    Returns:
        (B, P) mass in [0, 1]; NaN for samples without any valid agent (nothing to measure; drop them).
    """
    masked = risk.masked_fill(~key_mask[:, None, :], -math.inf)  # (B, P, N)
    top = masked.argmax(-1, keepdim=True)  # (B, P, 1)
    mass = attn.gather(-1, top)[..., 0]  # (B, P)
    has_any = key_mask.any(-1)[:, None].expand_as(mass)  # (B, P)
    return torch.where(has_any, mass, torch.full_like(mass, math.nan))
