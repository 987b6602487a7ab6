"""The same checkpoint and episode seeds driven natively and through the Bench2Drive bridge (issue 13), side by side.

Runs (or resumes) both closed-loop runs, then pairs their episodes by seed and writes OUT/bridge_vs_native.md and .json:
per driver the mean scores, and the bridge-minus-native difference with its bootstrap 95 % CI over the paired
episodes and the exact McNemar test on collisions (gamead.metrics.paired.paired_difference, native as A and the bridge
as B). The native run uses the PID ego (Bench2Drive's controller and the kinematic bicycle); the bridge drives the
leaderboard agent, which runs the same model at 2 Hz and the same PID at 20 Hz, through the bridge's own
throttle/brake/steer bicycle (docs/bench2drive.md).

    OMP_NUM_THREADS=1 .venv/bin/python -m experiments.bench2drive.bridge_vs_native \
        --planner runs/study/models/gamead-seed0/checkpoint.pt --family intersection --episodes 20 --seed 40000 \
        --out results/bench2drive_bridge
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from gamead.io import atomic_open, write_json
from gamead.metrics.paired import LABELS, PAIRED_KEYS, paired_difference

KEYS = (*PAIRED_KEYS, "success")


def main(argv: list[str] | None = None) -> int:
    from gamead.sim.closed_loop import ClosedLoopConfig, finished_episodes, run_closed_loop

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--planner", required=True)
    parser.add_argument("--family", default="intersection")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=40_000)
    parser.add_argument("--shard", default="0/1", help="i/n: drive only this shard (run the report with 0/1 last)")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    from gamead.bench2drive.bridge import closed_loop_hooks
    from gamead.sim.closed_loop import parse_shard

    shard = parse_shard(args.shard)
    common = {"planner": args.planner, "family": args.family, "out": args.out, "episodes": args.episodes,
              "seed": args.seed, "shard": shard}  # fmt: skip
    native = ClosedLoopConfig(**common, ego="pid")
    through, world_factory, factory = closed_loop_hooks(args.planner)
    bridge = ClosedLoopConfig(**common, through="bench2drive", through_config=through)
    seconds = {}
    for name, cfg, hooks in (("native", native, {}), ("bridge", bridge, {"world_factory": world_factory,
                                                                          "factory": factory})):  # fmt: skip
        start = time.perf_counter()
        run_closed_loop(cfg, progress=False, **hooks)
        seconds[name] = time.perf_counter() - start
    if shard != (0, 1):
        return 0
    runs = {"native": finished_episodes(native), "bridge": finished_episodes(bridge)}
    seeds = sorted(set(runs["native"]) & set(runs["bridge"]))
    result = {"planner": args.planner, "family": args.family, "seeds": [args.seed, args.seed + args.episodes - 1],
              "pairs": len(seeds), "command": "python " + " ".join(sys.argv), "seconds_this_call": seconds,
              "means": {}, "diff": {}}  # fmt: skip
    paired = paired_difference({0: (runs["native"], runs["bridge"])}, KEYS)
    for key, d in paired["scores"].items():
        result["means"][key] = {"native": d["a"], "bridge": d["b"]}
        result["diff"][key] = {k: d[k] for k in ("label", "mean", "ci_low", "ci_high")}
    result["mcnemar"] = paired["mcnemar"]
    result["episode_seconds"] = {n: float(np.mean([runs[n][s].get("seconds", np.nan) for s in seeds])) for n in runs}
    out = Path(args.out)
    write_json(result, out / "bridge_vs_native.json")
    last = args.seed + args.episodes - 1
    lines = ["# One checkpoint, natively and through the Bench2Drive bridge", "",
             f"Checkpoint `{args.planner}`, family `{args.family}`, episode seeds {args.seed}..{last} "
             f"({len(seeds)} paired). Command: `{result['command']}`.", "",
             "| score | native (PID ego) | bridge (leaderboard agent) | bridge − native [95 % CI] |",
             "|---|---|---|---|"]  # fmt: skip
    for key in KEYS:
        m, d = result["means"][key], result["diff"][key]
        lines.append(f"| {LABELS[key]} | {m['native']:.1f} | {m['bridge']:.1f} | {d['mean']:.1f} [{d['ci_low']:.1f}, "
                     f"{d['ci_high']:.1f}] |")  # fmt: skip
    mc = result["mcnemar"]
    es = result["episode_seconds"]
    lines += ["", f"McNemar on collisions: only the bridge {mc['only_b']}, only native {mc['only_a']}, "
              f"p = {mc['p']:.3g}. Wall seconds per episode (one core, other jobs running): native "
              f"{es['native']:.1f}, bridge {es['bridge']:.1f}.", ""]  # fmt: skip
    with atomic_open(out / "bridge_vs_native.md", "w") as handle:
        handle.write("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
