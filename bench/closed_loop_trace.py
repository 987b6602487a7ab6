"""How collision-aware rescoring behaves in closed loop: per keyframe, what the planner's flags said and what it chose.

bench/rescore_probe.py found GameAD's candidates and flags no worse than the baseline's on logged frames, yet in
closed loop rescoring rescues the baseline from more collisions than GameAD. This drives trained checkpoints through
closed-loop episodes (as `gamead closed-loop` does: make_world, planner_factory, run_episode, PID ego by default) and
records at every keyframe the command's modes flagged by rescoring (`motion_planner.plan_collisions`, on the model's
own predicted agent motion), the raw best mode (the last layer's plan score; the study's models have no RCES score
term) and the chosen one. Per checkpoint and family:

- keyframes with some mode flagged, with every mode flagged (rescoring can do nothing), with an override (the chosen
  mode is not the raw best), and with a flip (the chosen mode index differs from the previous keyframe's);
- for the episodes that end in a collision, the last planned keyframe before it: nothing flagged (the flags missed
  it), some flagged (rescoring chose an unflagged mode that still collided) or every mode flagged (no way out);
- the mean ego speed.

Run on validation episode seeds (30000+), never on a study's test seeds, and from a checkout of the code the
checkpoints' study ran (docs/study.md), so that the world is the study's:

    cd /tmp/study_code && SDL_VIDEODRIVER=offscreen OMP_NUM_THREADS=1 PYTHONPATH=/tmp/study_code \
        /work/main/.venv/bin/python /work/main/bench/closed_loop_trace.py \
        --checkpoints /work/main/runs/study/models/{gamead,baseline}-seed0/checkpoint.pt --episodes 20 \
        --seed 30000 --workers 2 --out /work/main/results/study_crowd/closed_loop_trace
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import multiprocessing
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

FAMILIES = ("city", "highway", "intersection", "merge", "roundabout")
ENDINGS = ("none flagged", "some flagged", "all flagged")
"""The rescoring state of a collision episode's last planned keyframe."""


class TracingPlanner:
    """Drives like the checkpoint planner `inner` and keeps, per keyframe, (flags (M,), raw best, chosen, speed)."""

    def __init__(self, inner: Any) -> None:
        from gamead.sim.replay import OutputTap

        self.inner = inner
        self.tap = OutputTap(inner.model)
        inner.model = self.tap
        self.steps: list[tuple[np.ndarray, int, int, float]] = []

    def reset(self, seed: int) -> None:
        self.steps = []
        self.inner.reset(seed)

    def plan(self, frame: Any) -> np.ndarray:
        from gamead.planning.motion_planner import NUM_COMMANDS, plan_collisions
        from gamead.sim.replay import ego_speed

        plan = self.inner.plan(frame)
        out, tokens = self.tap.last.planner, self.tap.last.tokens
        last, m = out.layers[-1], out.command_plans.shape[1]
        flags = plan_collisions(out.command_plans, last, tokens, self.tap.model.planner.cfg)[0].numpy()
        command, chosen = divmod(int(out.chosen_index[0]), m)  # chosen_index = command x modes + mode
        raw = int(last.plan_score[0].view(NUM_COMMANDS, m)[command].argmax())
        self.steps.append((flags.astype(bool), raw, chosen, ego_speed(frame)))
        return plan


def drive_wrapped(ckpt: str, family: str, seeds: list[int], ego: str, wrap: Callable[[Any], Any]) -> Iterator:
    """Drive `seeds` of `family` with the checkpoint's planner wrapped by `wrap` (as `gamead closed-loop` drives:
    make_world, planner_factory, run_episode); yields (the episode's record, the wrapper) per seed."""
    import torch

    from gamead.sim.closed_loop import ClosedLoopConfig, make_world, run_episode
    from gamead.sim.planners import planner_factory

    torch.set_num_threads(1)
    for seed in seeds:
        cfg = ClosedLoopConfig(planner=ckpt, family=family, out="", episodes=1, seed=seed, ego=ego)
        world = make_world(cfg)
        planner = wrap(planner_factory(ckpt, cfg.rescore)(world))
        yield run_episode(world, planner, seed, cfg), planner


def trace_episodes(ckpt: str, family: str, seeds: list[int], ego: str) -> list[dict[str, Any]]:
    """Drive `seeds` of `family` with the checkpoint; one dict per episode (its record's outcome and its trace)."""
    out = []
    for (record, planner), seed in zip(drive_wrapped(ckpt, family, seeds, ego, TracingPlanner), seeds, strict=True):
        flags = np.asarray([s[0] for s in planner.steps], dtype=bool)
        out.append({"seed": seed, "collision": float(record["collision"]), "collided_with": record["collided_with"],
                    "route_completion": float(record["route_completion"]), "flags": flags.tolist(),
                    "raw": [s[1] for s in planner.steps], "chosen": [s[2] for s in planner.steps],
                    "speed": [s[3] for s in planner.steps]})  # fmt: skip
    return out


def ending(episode: dict[str, Any]) -> str | None:
    """The rescoring state of a collision episode's last planned keyframe (None: no collision or no keyframe)."""
    if not episode["collision"] or not episode["flags"]:
        return None
    last = np.asarray(episode["flags"][-1], dtype=bool)
    return ENDINGS[0] if not last.any() else ENDINGS[2] if last.all() else ENDINGS[1]


def summarise(episodes: list[dict[str, Any]]) -> dict[str, Any]:
    """The table's columns over the episodes of one (checkpoint, family) or more."""
    traced = [e for e in episodes if e["raw"]]  # an episode that ended before its first plan has no keyframe
    flags = [np.asarray(e["flags"], dtype=bool) for e in traced]  # (keyframes, modes) each
    kf = sum(len(f) for f in flags)
    if not kf:
        return {"episodes": len(episodes), "keyframes": 0}
    chosen = [np.asarray(e["chosen"]) for e in traced]
    flips = sum(int((c[1:] != c[:-1]).sum()) for c in chosen)
    ends = [ending(e) for e in episodes]
    return {
        "episodes": len(episodes),
        "keyframes": kf,
        "collisions": int(sum(e["collision"] for e in episodes)),
        "any_flagged": sum(int(f.any(1).sum()) for f in flags) / kf,
        "all_flagged": sum(int(f.all(1).sum()) for f in flags) / kf,
        "override": sum(int((np.asarray(e["raw"]) != c).sum()) for e, c in zip(traced, chosen, strict=True)) / kf,
        "flip": flips / max(kf - len(traced), 1),  # over keyframe-to-keyframe transitions
        "speed": float(np.mean(np.concatenate([np.asarray(e["speed"]) for e in traced]))),
        "collision_endings": {name: ends.count(name) for name in ENDINGS},
    }


def probe_args(doc: str, argv: list[str] | None, script: str, checkpoints_help: str) -> argparse.Namespace | None:
    """The arguments of a closed-loop probe (checkpoints, families, episodes per family from a first seed, ego,
    workers, out); None after printing `SCRIPT: error: ...` when a checkpoint is missing or a count is below 1."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--checkpoints", nargs="+", required=True, help=checkpoints_help or None)
    parser.add_argument("--families", nargs="+", default=list(FAMILIES), choices=FAMILIES)
    parser.add_argument("--episodes", type=int, default=20, help="per family")
    parser.add_argument("--seed", type=int, default=30000, help="the first episode seed (validation: 30000+)")
    parser.add_argument("--ego", default="pid")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--out", required=True, help="writes OUT.json and OUT.md")
    args = parser.parse_args(argv)
    missing = [c for c in args.checkpoints if not Path(c).is_file()]
    if missing or args.episodes < 1 or args.workers < 1:
        problem = f"--checkpoints: no such file {missing[0]}" if missing else "--episodes and --workers must be >= 1"
        print(f"{script}: error: {problem}", file=sys.stderr)
        return None
    return args


def main(argv: list[str] | None = None) -> int:
    from report_io import checkout_commit, write_results

    from gamead.study.report import code_commit

    args = probe_args(__doc__, argv, "closed_loop_trace.py", "")
    if args is None:
        return 2
    start = time.perf_counter()
    seeds = list(range(args.seed, args.seed + args.episodes))
    jobs = {(Path(c).parent.name, f, i): (c, f, seeds[i :: args.workers], args.ego)
            for c in args.checkpoints for f in args.families for i in range(args.workers)}  # fmt: skip
    context = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=args.workers, mp_context=context) as pool:
        done = {key: pool.submit(trace_episodes, *job) for key, job in jobs.items()}
        traced = {key: future.result() for key, future in done.items()}
    names = list(dict.fromkeys(Path(c).parent.name for c in args.checkpoints))
    per = {n: {f: sorted((e for (m, g, _), eps in traced.items() if (m, g) == (n, f) for e in eps),
                         key=lambda e: e["seed"]) for f in args.families} for n in names}  # fmt: skip
    rows = {n: {**{f: summarise(per[n][f]) for f in args.families},
                "all": summarise([e for f in args.families for e in per[n][f]])} for n in names}  # fmt: skip
    result = {"checkpoints": args.checkpoints, "families": args.families, "seeds": seeds, "ego": args.ego,
              "rows": rows, "episodes": per, "command": "python " + " ".join(sys.argv), "commit": code_commit(),
              "script_commit": checkout_commit(),
              "seconds": time.perf_counter() - start}  # fmt: skip
    out = Path(args.out)
    lines = ["# Collision-aware rescoring in closed loop, keyframe by keyframe", "",
             f"Episode seeds {seeds[0]}-{seeds[-1]} per family, ego `{args.ego}`, rescoring on. Code (gamead) at "
             f"`{result['commit']}`, this script at `{result['script_commit']}`; command: `{result['command']}` "
             f"({result['seconds']:.0f} s, {args.workers} "
             "workers). Shares of keyframes in %. Collision endings: the rescoring state at the last planned keyframe "
             "of each collision episode.", "",
             "| family | model | episodes | col | keyframes | some mode flagged | every mode flagged | override | "
             "flip | speed m/s | collisions: none flagged / some flagged / all flagged |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for family in [*args.families, "all"]:
        for name in names:
            r = rows[name][family]
            if not r["keyframes"]:
                continue
            endings = " / ".join(str(r["collision_endings"][k]) for k in ENDINGS)
            lines.append(f"| {family} | {name} | {r['episodes']} | {r['collisions']} | {r['keyframes']} | "
                         f"{100 * r['any_flagged']:.1f} | {100 * r['all_flagged']:.1f} | {100 * r['override']:.1f} | "
                         f"{100 * r['flip']:.1f} | {r['speed']:.2f} | {endings} |")  # fmt: skip
    write_results(out, result, lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
