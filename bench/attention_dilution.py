"""Attention dilution, synthetic version: attention mass on the one threatening agent as irrelevant agents are added.

The paper motivates MRSA by "global attention dilution": with plain cross-attention, a safety-critical agent's share
of the attention shrinks as background agents are added. Each random scene here has one threat (ahead of the ego and
driving at it) among N - 1 irrelevant agents (20-60 m away, driving away). Agent tokens come from a randomly
initialised MLP of the agent state, plan queries from a randomly initialised MLP of the plan template: the modules
are measured AT INITIALISATION, so this shows what the risk prior and top-M selection do by construction, before any
learning. The trained-model study (the same measure, `attention_mass_on_top_risk`, on real world scenes) belongs to
the evidence script that runs after training.

All variants share the same weights (the state dict is copied), so the only differences are top-M and beta * R_bar:
"top-M only" is MRSA with beta = 0, "beta only" is MRSA with M = N (every agent kept).

    OMP_NUM_THREADS=1 .venv/bin/python bench/attention_dilution.py --agents 8 16 32 64 --scenes 200
"""

from __future__ import annotations

import argparse
import math
import sys

import torch
from torch import nn

from gamead.planning.risk import RiskConfig, risk_matrix
from gamead.planning.sparse_attention import (
    MinimaxRiskSparseAttention,
    MRSAConfig,
    PlainCrossAttention,
    attention_mass_on_top_risk,
)

PLAN_MODES, PLAN_STEPS, MOTION_MODES, MOTION_STEPS, DT = 6, 6, 6, 12, 0.5


def plan_templates(batch: int) -> torch.Tensor:
    """(B, P, T, 2) straight and gently curving plans at 4-10 m/s, ego frame."""
    t = DT * torch.arange(1, PLAN_STEPS + 1)
    speed = torch.linspace(4.0, 10.0, PLAN_MODES)[:, None]  # (P, 1)
    bend = torch.linspace(-0.1, 0.1, PLAN_MODES)[:, None]  # (P, 1) lateral acceleration-like term
    plan = torch.stack([speed * t, bend * (speed * t) ** 2 / 10], -1)  # (P, T, 2)
    return plan[None].expand(batch, -1, -1, -1).contiguous()  # (B, P, T, 2)


def synthetic_scenes(batch: int, agents: int, gen: torch.Generator) -> tuple[torch.Tensor, ...]:
    """Agent 0 is the threat, agents 1.. are irrelevant -> pos (B, N, 2), vel (B, N, 2), motion (B, N, A, T, 2)."""
    angle = torch.rand(batch, agents, generator=gen) * 2 * math.pi
    radius = 20.0 + 40.0 * torch.rand(batch, agents, generator=gen)
    direction = torch.stack([angle.cos(), angle.sin()], -1)  # (B, N, 2)
    pos = radius[..., None] * direction
    vel = (2.0 + 8.0 * torch.rand(batch, agents, 1, generator=gen)) * direction  # away from the ego
    pos[:, 0] = torch.stack([12.0 + 8.0 * torch.rand(batch, generator=gen), torch.randn(batch, generator=gen)], -1)
    vel[:, 0] = torch.stack([-(4.0 + 4.0 * torch.rand(batch, generator=gen)), torch.zeros(batch)], -1)  # head-on
    heading_noise = 0.15 * torch.randn(batch, agents, MOTION_MODES, generator=gen)  # (B, N, A)
    c, s = heading_noise.cos()[..., None], heading_noise.sin()[..., None]
    v = vel[:, :, None]  # (B, N, 1, 2)
    mode_vel = torch.cat([c * v[..., :1] - s * v[..., 1:], s * v[..., :1] + c * v[..., 1:]], -1)  # (B, N, A, 2)
    t = DT * torch.arange(1, MOTION_STEPS + 1)
    motion = pos[:, :, None, None] + mode_vel[:, :, :, None] * t[:, None]  # (B, N, A, T, 2)
    return pos, vel, motion


def _mlp(inp: int, dim: int) -> nn.Module:
    return nn.Sequential(nn.Linear(inp, dim), nn.ReLU(), nn.Linear(dim, dim))


@torch.no_grad()
def dilution_row(agents: int, scenes: int, dim: int, top_m: int, beta: float, seed: int) -> dict[str, float]:
    """Mean attention mass on the highest-risk agent for plain attention and MRSA over `scenes` random scenes."""
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    agent_enc, plan_enc = _mlp(4, dim), _mlp(PLAN_STEPS * 2, dim)
    mrsa = MinimaxRiskSparseAttention(MRSAConfig(embed_dim=dim, top_m=top_m, beta=beta))
    variants = {
        "plain": PlainCrossAttention(MRSAConfig(embed_dim=dim)),
        "mrsa": mrsa,
        "top_m_only": MinimaxRiskSparseAttention(MRSAConfig(embed_dim=dim, top_m=top_m, beta=0.0)),
        "beta_only": MinimaxRiskSparseAttention(MRSAConfig(embed_dim=dim, top_m=agents, beta=beta)),
    }
    for module in variants.values():
        module.load_state_dict(mrsa.state_dict())
        module.eval()
    plan = plan_templates(scenes)
    pos, vel, motion = synthetic_scenes(scenes, agents, gen)
    mask = torch.ones(scenes, agents, dtype=torch.bool)
    risk = risk_matrix(plan, motion, pos, torch.ones(scenes, agents), mask, RiskConfig())  # (B, P, N)
    tokens = agent_enc(torch.cat([pos / 50.0, vel / 10.0], -1))  # (B, N, C)
    query = plan_enc(plan.flatten(2) / 30.0)  # (B, P, C)
    row = {"agents": agents, "uniform": 1.0 / agents}
    row["threat_is_top_risk"] = (risk.argmax(-1) == 0).float().mean().item()
    for name, module in variants.items():
        _, attn = module(query, tokens, tokens, risk, mask)
        row[name] = attention_mass_on_top_risk(attn, risk, mask).mean().item()
    row["ratio"] = row["mrsa"] / row["plain"]
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--agents", type=int, nargs="+", default=[8, 16, 32, 64])
    parser.add_argument("--scenes", type=int, default=200)
    parser.add_argument("--dim", type=int, default=256)
    parser.add_argument("--top-m", type=int, default=8)
    parser.add_argument("--beta", type=float, default=2.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", help="optional JSON path for the rows (written atomically)")
    args = parser.parse_args(argv)
    rows = [dilution_row(n, args.scenes, args.dim, args.top_m, args.beta, args.seed) for n in args.agents]
    print(
        f"attention mass on the highest-risk agent at init; {args.scenes} scenes, C={args.dim}, "
        f"top_m={args.top_m}, beta={args.beta}, tau={RiskConfig().tau} s, sigma={RiskConfig().sigma} m"
    )
    print("| N | 1/N | plain | MRSA | MRSA / plain | top-M only (beta 0) | beta only (M = N) | threat is top-risk |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['agents']} | {r['uniform']:.3f} | {r['plain']:.3f} | {r['mrsa']:.3f} | {r['ratio']:.2f} | "
            f"{r['top_m_only']:.3f} | {r['beta_only']:.3f} | {r['threat_is_top_risk']:.2f} |"
        )
    if args.out:
        from gamead.io import write_json

        write_json({"config": vars(args), "rows": rows}, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
