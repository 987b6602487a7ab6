"""Does a trained GameAD attend to the agents its own risk matrix ranks first? Per family, on held-out frames.

For each frame (chosen plan mode, last planner layer) with at least two agents and a largest risk of at least
`--min-risk`: the attention mass on the agent of the largest risk R (the model's own minimax risk, the one MRSA's
prior uses), the largest attention mass on any agent, and whether the top-risk agent is the most attended. The model
runs over the scenes in time order with its memory (gamead.evaluate.run_model), GT command.

    OMP_NUM_THREADS=1 .venv/bin/python bench/mrsa_attention_vs_risk.py --data runs/study/world --first-index 72 \
        --checkpoint runs/study/models/gamead-seed0/checkpoint.pt --out results/mrsa_attention_vs_risk
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

from gamead.io import atomic_open, write_json


def measure(ckpt: str, data: str, scenes: list[str], min_risk: float) -> dict[str, float]:
    from gamead.checkpoint import model_from_checkpoint
    from gamead.evaluate import run_model

    model = model_from_checkpoint(ckpt)[0]
    rows: list[tuple[float, float, float, int, float]] = []

    def on_batch(batch, out, keep) -> None:
        att, risk, chosen = out.planner.attention, out.planner.risk, out.planner.chosen_index
        for b in keep:
            a, r, m = att[b, chosen[b]], risk[b, chosen[b]], batch.agent_mask[b]
            if int(m.sum()) < 2 or float(r.max()) < min_risk:
                continue
            top = int(r.argmax())
            rows.append((float(a[top]), float(a[m].max()), float(a[m].argmax() == top), int(m.sum()), float(r.max())))

    run_model(model, data, scenes, 8, progress=False, on_batch=on_batch)
    if not rows:
        return {"frames": 0}
    r = np.asarray(rows)
    return {"frames": len(rows), "att_top_risk": float(r[:, 0].mean()), "att_max": float(r[:, 1].mean()),
            "top_risk_most_attended": float(r[:, 2].mean()), "agents": float(r[:, 3].mean()),
            "max_risk": float(r[:, 4].mean())}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    from gamead.data.store import list_scenes

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--checkpoint", required=True, help="a GameAD checkpoint with MRSA on")
    parser.add_argument("--first-index", type=int, default=0, help="scenes <family>-<index> with index >= this")
    parser.add_argument("--scenes-per-family", type=int, default=6)
    parser.add_argument("--min-risk", type=float, default=0.05)
    parser.add_argument("--out", required=True, help="writes OUT.json and OUT.md")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    start = time.perf_counter()
    scenes = list_scenes(args.data)
    families = list(dict.fromkeys(s.rsplit("-", 1)[0] for s in scenes))
    rows = {}
    for family in families:
        mine = [s for s in scenes if s.rsplit("-", 1)[0] == family and int(s.rsplit("-", 1)[1]) >= args.first_index]
        rows[family] = measure(args.checkpoint, args.data, mine[: args.scenes_per_family], args.min_risk)
    result = {"checkpoint": args.checkpoint, "data": args.data, "first_index": args.first_index,
              "scenes_per_family": args.scenes_per_family, "min_risk": args.min_risk, "rows": rows,
              "command": "python " + " ".join(sys.argv), "seconds": time.perf_counter() - start}  # fmt: skip
    out = Path(args.out)
    write_json(result, out.with_suffix(".json"))
    lines = ["# MRSA: attention against the model's own risk ranking (held-out frames)", "",
             f"Checkpoint `{args.checkpoint}`; the first {args.scenes_per_family} scenes of each family from index "
             f"{args.first_index}; frames with a largest risk >= {args.min_risk}. Command: `{result['command']}` "
             f"({result['seconds']:.0f} s).", "",
             "| family | frames | mean agents | mean largest risk | attention on the top-risk agent | largest "
             "attention on any agent | top-risk agent most attended |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    for family, r in rows.items():
        if not r["frames"]:
            lines.append(f"| {family} | 0 | | | | | |")
            continue
        share = 100 * r["top_risk_most_attended"]
        lines.append(f"| {family} | {r['frames']} | {r['agents']:.1f} | {r['max_risk']:.3f} | "
                     f"{r['att_top_risk']:.3f} | {r['att_max']:.3f} | {share:.0f} % |")  # fmt: skip
    with atomic_open(out.with_suffix(".md"), "w") as handle:
        handle.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
