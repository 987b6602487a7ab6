"""Longitudinal behaviour of trained planners on held-out frames: how far the plan modes go, and whether they brake.

Issue 12's replays of GameAD's excess collisions on motorways are rear-end collisions: the chosen plan runs into the
leader at speed. Collision-aware rescoring can only avoid that if some mode of the command is slow enough. Per
checkpoint and family, over held-out frames with a full 3 s GT future (model run in time order with its memory, GT
command), this measures, with d = the 3 s travel (norm of the last waypoint, metres):

- spread: max - min of d over the command's modes (how different the speeds on offer are);
- chosen - GT: the chosen plan's d minus the GT's (positive: the plan goes further than the expert did);
- on braking frames (the expert's d below 85 % of the constant-speed travel, 3 s x the current speed from the ego
  history): chosen - GT, and the share of frames where some mode's d is within 2 m of the GT's or below it (a slow
  enough mode is on offer).

    OMP_NUM_THREADS=1 .venv/bin/python bench/plan_modes.py --data runs/study/world --first-index 64 \
        --scenes-per-family 8 --checkpoints runs/study/models/{gamead,baseline}-seed{0,1}/checkpoint.pt \
        --out results/plan_modes
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from report_io import add_heldout_args, heldout_scenes, write_results

BRAKING = 0.85
"""A frame is a braking frame when the expert's 3 s travel is below this share of the constant-speed travel."""
SLOW_ENOUGH = 2.0
"""Metres: a mode whose 3 s travel is at most the GT's plus this counts as a slow enough option."""


def frame_rows(ckpt: str, data: str, scenes: list[str]) -> np.ndarray:
    """(F, 5) per held-out frame: GT travel, constant-speed travel, chosen travel, min and max mode travel."""
    from gamead.checkpoint import model_from_checkpoint
    from gamead.evaluate import run_model

    model = model_from_checkpoint(ckpt)[0]
    rows: list[tuple[float, ...]] = []

    def on_batch(batch, out, keep) -> None:
        modes = out.planner.command_plans[:, :, -1].norm(dim=-1)  # (B, modes)
        chosen = out.planner.plan[:, -1].norm(dim=-1)  # (B,)
        gt = batch.ego_future[:, -1].norm(dim=-1)  # (B,)
        hist, hist_ok = batch.ego_history, batch.ego_history_mask  # (B, H, 2), (B, H)
        speed = hist[:, -1].norm(dim=-1) / 0.5  # (B,) the newest history point is 0.5 s back
        for b in keep:
            if not bool(batch.ego_future_mask[b].all()) or not bool(hist_ok[b, -1]):
                continue
            rows.append((float(gt[b]), float(3.0 * speed[b]), float(chosen[b]), float(modes[b].min()),
                         float(modes[b].max())))  # fmt: skip

    run_model(model, data, scenes, 8, progress=False, on_batch=on_batch)
    return np.asarray(rows, dtype=np.float64).reshape(-1, 5)


def summarise(r: np.ndarray) -> dict[str, float]:
    """The table's columns of one (checkpoint, family)."""
    if not len(r):
        return {"frames": 0}
    gt, cv, chosen, lo, hi = r.T
    brake = gt < BRAKING * cv
    out = {"frames": len(r), "spread": float((hi - lo).mean()), "chosen_minus_gt": float((chosen - gt).mean()),
           "braking_frames": int(brake.sum())}  # fmt: skip
    if brake.any():
        out["braking_chosen_minus_gt"] = float((chosen - gt)[brake].mean())
        out["braking_slow_option"] = float((lo <= gt + SLOW_ENOUGH)[brake].mean())
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_heldout_args(parser)
    parser.add_argument("--out", required=True, help="writes OUT.json and OUT.md")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    start = time.perf_counter()
    picked = heldout_scenes(args.data, args.first_index, args.scenes_per_family)
    families = list(picked)
    rows: dict[str, dict[str, dict[str, float]]] = {}
    for ckpt in args.checkpoints:
        name = Path(ckpt).parent.name
        rows[name] = {f: summarise(frame_rows(ckpt, args.data, picked[f])) for f in families}
    result = {"checkpoints": args.checkpoints, "data": args.data, "first_index": args.first_index,
              "scenes_per_family": args.scenes_per_family, "rows": rows, "command": "python " + " ".join(sys.argv),
              "seconds": time.perf_counter() - start}  # fmt: skip
    out = Path(args.out)
    lines = ["# Plan modes on held-out frames: how far they go, and whether they brake", "",
             f"The first {args.scenes_per_family} scenes of each family from index {args.first_index}, frames with a "
             f"full 3 s GT future. Command: `{result['command']}` ({result['seconds']:.0f} s). d = 3 s travel (m); "
             f"braking frames: the expert's d below {BRAKING:.0%} of 3 s at the current speed; slow option: some "
             f"mode's d at most the GT's + {SLOW_ENOUGH:.0f} m.", "",
             "| family | model | frames | mode spread of d (m) | chosen − GT d (m) | braking frames | chosen − GT d on "
             "braking frames (m) | slow option on braking frames |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for family in families:
        for name in rows:
            r = rows[name][family]
            if not r["frames"]:
                continue
            brake = (f"{r['braking_chosen_minus_gt']:+.2f} | {100 * r['braking_slow_option']:.0f} %"
                     if r["braking_frames"] else "- | -")  # fmt: skip
            lines.append(f"| {family} | {name} | {r['frames']} | {r['spread']:.2f} | {r['chosen_minus_gt']:+.2f} | "
                         f"{r['braking_frames']} | {brake} |")  # fmt: skip
    write_results(out, result, lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
