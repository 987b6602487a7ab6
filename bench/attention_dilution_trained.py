"""Attention dilution with trained models on real world frames (issue 15): how much of the last planner layer's
plan-to-agent attention lands on the frame's real threat, GameAD (MRSA) against the baseline (plain attention), as the
number of agents in the frame grows.

The threat of a frame is the agent with the largest GT risk: the minimax risk kernel (gamead.planning.risk, the one
MRSA uses) between the expert's GT future drive and every agent's GT future, confidence 1. Frames whose largest GT
risk is below `--min-risk` have no real threat and are left out. Each model runs over the scenes in time order with its
memory (gamead.evaluate.run_model), GT command; the mass is averaged over the plan modes of the frame. Rows group the
frames by their number of agents; `1/N` is what uniform attention would give.

    OMP_NUM_THREADS=1 .venv/bin/python bench/attention_dilution_trained.py --data runs/study/world \
        --family city --first-index 72 --model GameAD=runs/study/models/gamead-seed0/checkpoint.pt \
        --model SparseDrive=runs/study/models/baseline-seed0/checkpoint.pt --out results/attention_dilution_trained
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from gamead.io import atomic_open, write_json

QUANTILES = (0.25, 0.5, 0.75)
"""The rows split the frames at these quantiles of their agent counts (so every row holds about a quarter)."""


def threats(batch, min_risk: float) -> tuple[np.ndarray, np.ndarray]:
    """(threat index (B,), has a threat (B,)) from the GT risk of the GT drive against the GT agent futures."""
    from gamead.planning.risk import risk_matrix
    from gamead.types import PLAN_STEPS

    plan = batch.ego_future[:, None].float()  # (B, 1, T, 2)
    motion = batch.agent_future[:, :, None, :PLAN_STEPS].float()  # (B, N, 1, T, 2)
    if motion.shape[1] == 0:
        empty = np.zeros(plan.shape[0], dtype=np.int64)
        return empty, empty.astype(bool)
    pos = batch.agent_boxes[..., :2].float()
    risk = risk_matrix(plan, motion, pos, torch.ones_like(batch.agent_mask, dtype=torch.float32), batch.agent_mask)
    top, index = risk[:, 0].max(-1)  # (B,)
    return index.numpy(), (top >= min_risk).numpy()


def measure(ckpt: str, data: str, scenes: list[str], min_risk: float) -> list[dict]:
    """Per frame with a threat: its agent count and the model's mean attention mass on the threat."""
    from gamead.checkpoint import model_from_checkpoint
    from gamead.evaluate import run_model

    model = model_from_checkpoint(ckpt)[0]
    rows: list[dict] = []

    def on_batch(batch, out, keep) -> None:
        attention = out.planner.attention  # (B, P, N)
        if attention.shape[-1] != batch.agent_mask.shape[1]:
            raise ValueError(f"{ckpt}: attention over {attention.shape[-1]} tokens, the frames hold "
                             f"{batch.agent_mask.shape[1]} agents (object mode expected)")  # fmt: skip
        index, real = threats(batch, min_risk)
        for b in keep:
            if real[b]:
                rows.append({"scene": batch.scene_id[b], "frame": int(batch.frame_index[b]),
                             "agents": int(batch.agent_mask[b].sum()),
                             "mass": float(attention[b, :, index[b]].mean())})  # fmt: skip

    run_model(model, data, scenes, 8, progress=False, on_batch=on_batch)
    return rows


def table(per_model: dict[str, list[dict]]) -> list[dict]:
    names = list(per_model)
    counts = np.asarray([r["agents"] for r in per_model[names[0]]])
    if counts.size == 0:
        return []
    edges = np.unique(np.quantile(counts, QUANTILES).round().astype(int))
    lows = [int(counts.min()), *(int(e) + 1 for e in edges)]
    highs = [*(int(e) for e in edges), int(counts.max())]
    out = []
    for low, high in zip(lows, highs, strict=True):
        picked = {n: [r for r in rows if low <= r["agents"] <= high] for n, rows in per_model.items()}
        first = picked[names[0]]
        if not first:
            continue
        row = {"agents": f"{low}-{high}", "frames": len(first),
               "mean_agents": float(np.mean([r["agents"] for r in first])),
               "uniform": float(np.mean([1.0 / r["agents"] for r in first]))}  # fmt: skip
        for name in names:
            row[name] = float(np.mean([r["mass"] for r in picked[name]]))
        out.append(row)
    return out


def markdown(result: dict) -> str:
    names = result["models"]
    lines = ["# Attention on the real threat, trained models, real world frames", "",
             f"Data `{result['data']}`, family `{result['family']}`, scenes from index {result['first_index']} "
             f"({result['num_scenes']} scenes, {result['frames']} frames with a threat of GT risk >= "
             f"{result['min_risk']}). Checkpoints: " + ", ".join(f"{n} `{p}`" for n, p in names.items()) + ".",
             f"Command: `{result['command']}`; {result['seconds']:.0f} s.", "",
             "Mean mass of the last planner layer's plan-to-agent attention on the frame's threat (the agent with the "
             "largest GT risk against the expert's drive), over plan modes and frames.", "",
             "| agents | frames | mean agents | 1/N | " + " | ".join(names) + " | ratio |",
             "|---|---|---|---|" + "---|" * len(names) + "---|"]  # fmt: skip
    first, last = next(iter(names)), list(names)[-1]
    for row in result["rows"]:
        ratio = row[first] / row[last] if row[last] > 0 else float("nan")
        cells = " | ".join(f"{row[n]:.3f}" for n in names)
        lines.append(f"| {row['agents']} | {row['frames']} | {row['mean_agents']:.1f} | {row['uniform']:.3f} | "
                     f"{cells} | {ratio:.2f} |")  # fmt: skip
    lines += ["", f"ratio = {first} / {last}."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    from gamead.data.store import list_scenes

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--family", default="city")
    parser.add_argument("--first-index", type=int, default=0, help="scenes <family>-<index> with index >= this")
    parser.add_argument("--model", action="append", required=True, help="NAME=CHECKPOINT (first / last: the ratio)")
    parser.add_argument("--min-risk", type=float, default=0.1)
    parser.add_argument("--out", required=True, help="writes OUT.json and OUT.md")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    start = time.perf_counter()
    models = dict(spec.split("=", 1) for spec in args.model)
    scenes = [s for s in list_scenes(args.data) if s.startswith(f"{args.family}-")
              and int(s.rsplit("-", 1)[1]) >= args.first_index]  # fmt: skip
    if not scenes:
        parser.error(f"--data {args.data}: no {args.family} scenes with index >= {args.first_index}")
    per_model = {name: measure(path, args.data, scenes, args.min_risk) for name, path in models.items()}
    result = {"data": args.data, "family": args.family, "first_index": args.first_index, "num_scenes": len(scenes),
              "models": models, "min_risk": args.min_risk, "frames": len(next(iter(per_model.values()))),
              "rows": table(per_model), "command": "python " + " ".join(sys.argv),
              "seconds": time.perf_counter() - start}  # fmt: skip
    out = Path(args.out)
    write_json({**result, "per_frame": per_model}, out.with_suffix(".json"))
    with atomic_open(out.with_suffix(".md"), "w") as handle:
        handle.write(markdown(result))
    print(markdown(result))
    print(json.dumps(result["rows"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
