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

    OMP_NUM_THREADS=1 .venv/bin/python -m experiments.attention.attention_dilution --agents 8 16 32 64 --scenes 200

With --city N the same measure runs on the real keyframes of N expert-driven episodes of the world's `city` family
(issue 15): the agents are every annotated box within 50 m of the ego, their positions and velocities those of the
frame, their motion modes the GT future (mode 0, continued at constant velocity past its end) and five constant-
velocity modes with heading noise; rows are grouped by the number of agents in the frame. The modules are still
at initialisation; the trained-model part of the study needs a model trained on the crowded world.
"""

from __future__ import annotations

import argparse
import math
import sys

import torch
from torch import nn

from gamead.config import MRSAConfig, RiskConfig
from gamead.planning.risk import risk_matrix
from gamead.planning.sparse_attention import MinimaxRiskSparseAttention, PlainCrossAttention, attention_mass_on_top_risk

PLAN_MODES, PLAN_STEPS, MOTION_MODES, MOTION_STEPS, DT = 6, 6, 6, 12, 0.5
HEADS, FFN_DIM = 8, 512
"""Attention heads and FFN width of the compared blocks."""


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
    mrsa = MinimaxRiskSparseAttention(MRSAConfig(top_m=top_m, beta=beta), dim, HEADS, FFN_DIM)
    variants = {
        "plain": PlainCrossAttention(dim, HEADS, FFN_DIM),
        "mrsa": mrsa,
        "top_m_only": MinimaxRiskSparseAttention(MRSAConfig(top_m=top_m, beta=0.0), dim, HEADS, FFN_DIM),
        "beta_only": MinimaxRiskSparseAttention(MRSAConfig(top_m=agents, beta=beta), dim, HEADS, FFN_DIM),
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


def frame_agents(frame, gen: torch.Generator, radius: float = 50.0) -> tuple[torch.Tensor, ...]:
    """pos (1, N, 2), vel (1, N, 2), motion (1, N, A, T, 2) of the boxes of a world Frame within `radius` m."""
    keep = torch.as_tensor((frame.agent_boxes[:, :2] ** 2).sum(-1) <= radius**2)
    pos = torch.as_tensor(frame.agent_boxes[:, :2], dtype=torch.float32)[keep]
    vel = torch.as_tensor(frame.agent_velocity, dtype=torch.float32)[keep]
    future = torch.as_tensor(frame.agent_future, dtype=torch.float32)[keep]  # (N, T, 2)
    valid = torch.as_tensor(frame.agent_future_mask)[keep]  # (N, T)
    t = DT * torch.arange(1, MOTION_STEPS + 1)
    cv = pos[:, None] + vel[:, None] * t[:, None]  # (N, T, 2)
    gt = torch.where(valid[..., None], future, cv)  # (N, T, 2)
    noise = 0.15 * torch.randn(len(pos), MOTION_MODES - 1, generator=gen)  # (N, A-1)
    c, s = noise.cos()[..., None], noise.sin()[..., None]
    v = vel[:, None]  # (N, 1, 2)
    mode_vel = torch.cat([c * v[..., :1] - s * v[..., 1:], s * v[..., :1] + c * v[..., 1:]], -1)  # (N, A-1, 2)
    noisy = pos[:, None, None] + mode_vel[:, :, None] * t[:, None]  # (N, A-1, T, 2)
    motion = torch.cat([gt[:, None], noisy], 1)  # (N, A, T, 2)
    return pos[None], vel[None], motion[None]


@torch.no_grad()
def city_rows(episodes: int, dim: int, top_m: int, beta: float, seed: int) -> list[dict[str, float]]:
    """Attention mass on the highest-risk agent over the city family's real keyframes, grouped by agent count."""
    from gamead.world import expert as expert_lib
    from gamead.world.families import family_config
    from gamead.world.world import World

    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    agent_enc, plan_enc = _mlp(4, dim), _mlp(PLAN_STEPS * 2, dim)
    mrsa = MinimaxRiskSparseAttention(MRSAConfig(top_m=top_m, beta=beta), dim, HEADS, FFN_DIM)
    plain = PlainCrossAttention(dim, HEADS, FFN_DIM)
    plain.load_state_dict(mrsa.state_dict())
    plan = plan_templates(1)
    groups: dict[str, list[tuple[float, float, int]]] = {}
    for i in range(episodes):
        world = World(family_config("city"))
        expert_lib.run_episode(world, expert_lib.Expert(), 70000 + i)
        for frame in world.frames(f"city-{i}"):
            pos, vel, motion = frame_agents(frame, gen)
            n = pos.shape[1]
            if n == 0:
                continue
            mask = torch.ones(1, n, dtype=torch.bool)
            risk = risk_matrix(plan, motion, pos, torch.ones(1, n), mask, RiskConfig())  # (1, P, N)
            tokens = agent_enc(torch.cat([pos / 50.0, vel / 10.0], -1))  # (1, N, C)
            query = plan_enc(plan.flatten(2) / 30.0)  # (1, P, C)
            masses = [attention_mass_on_top_risk(m(query, tokens, tokens, risk, mask)[1], risk, mask).mean().item()
                      for m in (plain, mrsa)]  # fmt: skip
            key = "<=16" if n <= 16 else "17-32" if n <= 32 else "33-48" if n <= 48 else ">48"
            groups.setdefault(key, []).append((masses[0], masses[1], n))
    rows = []
    for key in ("<=16", "17-32", "33-48", ">48"):
        if key in groups:
            arr = torch.tensor(groups[key], dtype=torch.float64)  # (F, 3)
            rows.append({"agents": key, "frames": len(arr), "mean_agents": arr[:, 2].mean().item(),
                         "plain": arr[:, 0].mean().item(), "mrsa": arr[:, 1].mean().item(),
                         "ratio": (arr[:, 1].mean() / arr[:, 0].mean()).item()})  # fmt: skip
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--agents", type=int, nargs="+", default=[8, 16, 32, 64])
    parser.add_argument("--scenes", type=int, default=200)
    parser.add_argument("--dim", type=int, default=256)
    parser.add_argument("--top-m", type=int, default=8)
    parser.add_argument("--beta", type=float, default=2.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", help="optional JSON path for the rows (written atomically)")
    parser.add_argument("--city", type=int, default=0, help="also measure on this many city-family episodes")
    args = parser.parse_args(argv)
    if args.city:
        city = city_rows(args.city, args.dim, args.top_m, args.beta, args.seed)
        print(f"city family, real keyframes of {args.city} expert episodes (modules at init)")
        print("| agents within 50 m | frames | mean N | 1/N | plain | MRSA | MRSA / plain |")
        print("|---|---|---|---|---|---|---|")
        for r in city:
            print(f"| {r['agents']} | {r['frames']} | {r['mean_agents']:.1f} | {1 / r['mean_agents']:.3f} | "
                  f"{r['plain']:.3f} | {r['mrsa']:.3f} | {r['ratio']:.2f} |")  # fmt: skip
        if args.out:
            from gamead.io import write_json

            write_json({"config": vars(args), "city_rows": city}, args.out.replace(".json", "_city.json"))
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
