"""What collision-aware rescoring can do for a trained planner: its candidate set, its flags and its misses.

Issue 12's study on the crowded world found rescoring doing most of the safety work: with it off, GameAD and the
baseline collide equally often in closed loop; with it on, it rescues the baseline from far more collisions than
GameAD. Rescoring (`motion_planner.plan_collisions`) flags a command mode whose ego box meets a confident agent along
the agent's most likely *predicted* motion, and chooses the best unflagged mode. So it can fail three ways: no mode
of the command is safe (the candidate set), the flags miss a mode that does collide (the motion prediction), or the
flags reject safe modes. Per checkpoint and family, over held-out frames with a full 3 s GT future (the model run in
time order with its memory, GT command, rescoring on as in the study), this measures against the GT future boxes
(REFERENCE section 2's collision rule, any of the 6 steps):

- modes GT-colliding: how many of the command's 6 modes meet a GT box; safe option: some mode meets none;
- top raw / chosen: the GT-collision rate of the best-scoring mode before rescoring and of the mode rescoring chose;
- flags: recall (share of GT-colliding modes flagged), precision (share of flagged modes that GT-collide), all
  flagged (frames where every mode is flagged, so rescoring does nothing);
- motion ADE: the agents' most likely predicted motion against their GT future over the plan's 3 s (agents within
  30 m, valid steps), the motion the flags are computed on.

The raw best mode is read from the last layer's plan scores (the study's models choose with no RCES score term,
`RCESConfig.consistency_weight` = 0, so these are the scores rescoring starts from).

    OMP_NUM_THREADS=1 .venv/bin/python bench/rescore_probe.py --data runs/study/world --first-index 64 \
        --scenes-per-family 8 --checkpoints runs/study/models/{gamead,baseline}-seed0/checkpoint.pt \
        --out results/study_crowd/rescore_probe
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from report_io import add_heldout_args, heldout_scenes, write_results

NEAR = 30.0
"""Metres: agents this close to the ego at t = 0 count in the motion ADE."""
COLUMNS = ("modes_colliding", "safe_option", "top_raw_collides", "chosen_collides", "flag_recall", "flag_precision",
           "all_flagged", "motion_ade")  # fmt: skip


def frame_rows(ckpt: str, data: str, scenes: list[str], motion_modes: int = 1) -> dict[str, np.ndarray]:
    """Per held-out frame: the GT collision of each command mode (F, M), the flags (F, M), the raw and chosen mode
    indices (F,), and per frame the near agents' ADE sum and count (F, 2). `motion_modes`: the planner's
    rescore_motion_modes (how many of each agent's most likely motion modes rescoring checks)."""
    import dataclasses

    from gamead.checkpoint import model_from_checkpoint
    from gamead.evaluate import run_model
    from gamead.metrics.planning import PlanningMetricParams, collisions
    from gamead.planning.motion_planner import NUM_COMMANDS, agent_boxes_along_motion, plan_collisions

    model = model_from_checkpoint(ckpt)[0]
    model.planner.cfg = dataclasses.replace(model.planner.cfg, rescore_motion_modes=motion_modes)
    cfg, params = model.planner.cfg, PlanningMetricParams()
    rows: dict[str, list] = {"gt": [], "flag": [], "raw": [], "chosen": [], "ade": []}

    def on_batch(batch, out, keep) -> None:
        plans = out.planner.command_plans  # (B, M, T, 2)
        b, m, t, _ = plans.shape
        last = out.planner.layers[-1]
        flags = plan_collisions(plans, last, out.tokens, cfg)  # (B, M)
        raw = last.plan_score.view(b, NUM_COMMANDS, m)[torch.arange(b), batch.command.clamp(0, NUM_COMMANDS - 1)]
        chosen = out.planner.chosen_index - batch.command * m
        boxes = batch.future_boxes[:, None].expand(-1, m, -1, -1, -1).reshape(b * m, *batch.future_boxes.shape[1:])
        mask = batch.future_box_mask[:, None].expand(-1, m, -1, -1).reshape(b * m, *batch.future_box_mask.shape[1:])
        gt = collisions(plans.reshape(b * m, t, 2), boxes, mask, params).any(-1).view(b, m)  # (B, M)
        motion = agent_boxes_along_motion(last, out.tokens, t)[:, :, 0, :, :2]  # (B, N, T, 2) the most likely
        err = (motion - batch.agent_future[:, :, :t]).norm(dim=-1)  # (B, N, T) over the plan's horizon
        ok = batch.agent_future_mask[:, :, :t] & batch.agent_mask[..., None]
        ok = ok & (batch.agent_boxes[:, :, None, :2].norm(dim=-1) <= NEAR)
        for i in keep:
            if not bool(batch.ego_future_mask[i].all()):
                continue
            rows["gt"].append(gt[i].numpy())
            rows["flag"].append(flags[i].numpy())
            rows["raw"].append(int(raw[i].argmax()))
            rows["chosen"].append(int(chosen[i]))
            rows["ade"].append((float(err[i][ok[i]].sum()), int(ok[i].sum())))

    with torch.no_grad():
        run_model(model, data, scenes, 8, progress=False, on_batch=on_batch)
    modes = cfg.plan_modes
    return {
        "gt": np.asarray(rows["gt"], dtype=bool).reshape(-1, modes),
        "flag": np.asarray(rows["flag"], dtype=bool).reshape(-1, modes),
        "raw": np.asarray(rows["raw"], dtype=np.int64),
        "chosen": np.asarray(rows["chosen"], dtype=np.int64),
        "ade": np.asarray(rows["ade"], dtype=np.float64).reshape(-1, 2),
    }


def summarise(r: dict[str, np.ndarray]) -> dict[str, float]:
    """The table's columns of one (checkpoint, family); NaN where a share has no denominator."""
    gt, flag = r["gt"], r["flag"]
    n = len(gt)
    if not n:
        return {"frames": 0}
    frames = np.arange(n)

    def share(num: np.ndarray, den: np.ndarray) -> float:
        return float(num.sum() / den.sum()) if den.sum() else float("nan")

    return {
        "frames": n,
        "modes_colliding": float(gt.sum(1).mean()),
        "safe_option": float((~gt).any(1).mean()),
        "top_raw_collides": float(gt[frames, r["raw"]].mean()),
        "chosen_collides": float(gt[frames, r["chosen"]].mean()),
        "flag_recall": share(flag & gt, gt),
        "flag_precision": share(flag & gt, flag),
        "all_flagged": float(flag.all(1).mean()),
        "motion_ade": share(r["ade"][:, 0], r["ade"][:, 1]),
    }


def main(argv: list[str] | None = None) -> int:
    from gamead.study.report import code_commit

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_heldout_args(parser)
    parser.add_argument(
        "--motion-modes",
        type=int,
        nargs="+",
        default=[1],
        help="rescore_motion_modes settings to run (each agent's most likely motion modes checked)",
    )
    parser.add_argument("--out", required=True, help="writes OUT.json and OUT.md")
    args = parser.parse_args(argv)
    missing = [c for c in args.checkpoints if not Path(c).is_file()]
    if missing or min(args.motion_modes) < 1:
        problem = f"--checkpoints: no such file {missing[0]}" if missing else "--motion-modes: expected values >= 1"
        print(f"rescore_probe.py: error: {problem}", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    start = time.perf_counter()
    picked = heldout_scenes(args.data, args.first_index, args.scenes_per_family)
    families = list(picked)
    rows: dict[str, dict[str, dict[str, float]]] = {}
    runs = [(c, k) for k in args.motion_modes for c in args.checkpoints]
    for ckpt, k in runs:
        name = Path(ckpt).parent.name + ("" if args.motion_modes == [1] else f" (K = {k})")
        per = {f: frame_rows(ckpt, args.data, picked[f], k) for f in families}
        rows[name] = {f: summarise(per[f]) for f in families}
        pooled = {key: np.concatenate([per[f][key] for f in families]) for key in per[families[0]]}
        rows[name]["all"] = summarise(pooled)
    result = {"checkpoints": args.checkpoints, "data": args.data, "first_index": args.first_index,
              "scenes_per_family": args.scenes_per_family, "motion_modes": args.motion_modes, "rows": rows,
              "command": "python " + " ".join(sys.argv),
              "seconds": time.perf_counter() - start, "commit": code_commit()}  # fmt: skip
    out = Path(args.out)
    lines = ["# What collision-aware rescoring can do: candidates, flags and misses on held-out frames", "",
             f"Scenes {args.scenes_per_family} per family from index {args.first_index}, frames with a full 3 s GT "
             f"future, rescoring on. Commit `{result['commit']}`, command: `{result['command']}` "
             f"({result['seconds']:.0f} s, one thread). Collisions are "
             "against the GT future boxes; flags are rescoring's (predicted motion; K: each agent's most likely "
             "motion modes checked, 1 = SparseDrive's rule). Shares in %; ADE in m.", "",
             "| family | model | frames | modes colliding (of 6) | safe option | top raw collides | chosen collides | "
             "flag recall | flag precision | all flagged | motion ADE |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for family in [*families, "all"]:
        for name in rows:
            r = rows[name][family]
            if not r["frames"]:
                continue
            cells = [f"{r['modes_colliding']:.2f}"] + [f"{100 * r[k]:.1f}" for k in COLUMNS[1:-1]]
            lines.append(f"| {family} | {name} | {r['frames']} | " + " | ".join(cells) + f" | {r['motion_ade']:.2f} |")
    write_results(out, result, lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
