"""Why a planner times out: per keyframe, whether the ego stands, what is in front of it, and whether its plan asks
to stand.

results/study_seeds.md found that where neither GameAD nor the baseline collides, GameAD times out more often
(3.2 -> 5.1 %) at equal efficiency: it does not drive slower, it stands longer somewhere. This drives trained
checkpoints through closed-loop episodes (as `gamead closed-loop` does: make_world, planner_factory, run_episode, PID
ego) and records at every keyframe the ego's speed, the length of its plan at 3 s, the nearest agent in its lane
ahead and whether anything crosses in front. A keyframe where the ego stands (speed < STAND m/s) is

- `queued`   an agent in the ego's lane (|y| < LANE m) within QUEUE m ahead: it waits behind someone;
- `crossing` otherwise, an agent within CROSS_AHEAD m ahead and CROSS_SIDE m aside that moves across the ego's path
             (|lateral speed| > CROSS_SPEED m/s), or a pedestrian or cyclist there: it yields;
- `clear`    nothing of the above: it stands with its way free.

and `plan stands` when its own plan covers less than PLAN_STANDS m in 3 s (the planner chose to stand; otherwise it
asks to go and the ego has not started yet). A keyframe crawls below CRAWL m/s, and an episode crawls when at least
CRAWL_EPISODE of its keyframes do. Per checkpoint: the mean speed, the crawling and standing keyframes, the kinds of
the standing ones, the time-outs, and the same over the episode seeds where neither collides and only one of the
first two checkpoints times out. `--from-json OUT.json` rebuilds OUT.md from a run's episodes without driving.

Run on validation episode seeds (30000+), never on a study's test seeds, from a checkout of the code the checkpoints'
study ran (docs/study.md), so that the world is the study's:

    cd /tmp/study_code && SDL_VIDEODRIVER=offscreen OMP_NUM_THREADS=1 PYTHONPATH=/tmp/study_code \\
        /work/main/.venv/bin/python /work/main/bench/stall_probe.py \\
        --checkpoints /work/main/runs/study/models/{gamead,baseline}-seed0/checkpoint.pt --episodes 20 \\
        --seed 30000 --workers 2 --out /work/main/results/study_ablations/stall_probe
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

FAMILIES = ("city", "highway", "intersection", "merge", "roundabout")
STAND = 0.5
LANE = 1.8
QUEUE = 12.0
CROSS_AHEAD = 20.0
CROSS_SIDE = 8.0
CROSS_SPEED = 0.5
PLAN_STANDS = 2.0
CRAWL = 2.0
CRAWL_EPISODE = 0.5
KINDS = ("queued", "crossing", "clear")
VULNERABLE = ("pedestrian", "bicycle", "motorcycle")


def keyframe_kind(boxes: np.ndarray, velocity: np.ndarray, classes: Sequence[str]) -> str:
    """What is in front of a standing ego (module docstring): queued, crossing or clear. Ego frame: x ahead, y left."""
    x, y = boxes[:, 0], boxes[:, 1]
    ahead = x > 0
    if (ahead & (x <= QUEUE) & (np.abs(y) < LANE)).any():
        return "queued"
    near = ahead & (x <= CROSS_AHEAD) & (np.abs(y) < CROSS_SIDE)
    crossing = near & (np.abs(velocity[:, 1]) > CROSS_SPEED) if len(velocity) else near
    vulnerable = near & np.isin(np.asarray(classes, dtype=object), VULNERABLE)
    return "crossing" if (crossing | vulnerable).any() else "clear"


class StallTracer:
    """Drives like the checkpoint planner `inner`; keeps per keyframe (speed, plan length at 3 s, kind or None)."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.steps: list[tuple[float, float, str | None]] = []

    def reset(self, seed: int) -> None:
        self.steps = []
        self.inner.reset(seed)

    def plan(self, frame: Any) -> np.ndarray:
        from gamead.sim.replay import ego_speed
        from gamead.types import AGENT_CLASSES

        plan = np.asarray(self.inner.plan(frame))
        speed = ego_speed(frame)
        reach = float(np.linalg.norm(plan[min(5, len(plan) - 1)]))  # waypoints every 0.5 s: index 5 is 3 s
        kind = None
        if speed < STAND:
            classes = [AGENT_CLASSES[int(c)] for c in frame.agent_class]
            kind = keyframe_kind(frame.agent_boxes, frame.agent_velocity, classes)
        self.steps.append((speed, reach, kind))
        return plan


def trace_episodes(ckpt: str, family: str, seeds: list[int], ego: str) -> list[dict[str, Any]]:
    """Drive `seeds` of `family` with the checkpoint; one dict per episode (its outcome and its keyframes)."""
    from closed_loop_trace import drive_wrapped

    out = []
    for (record, planner), seed in zip(drive_wrapped(ckpt, family, seeds, ego, StallTracer), seeds, strict=True):
        out.append({"seed": seed, "family": family, "collision": float(record["collision"]),
                    "timeout": float(record["timeout"]), "route_completion": float(record["route_completion"]),
                    "speed": [s[0] for s in planner.steps], "reach": [s[1] for s in planner.steps],
                    "kind": [s[2] for s in planner.steps]})  # fmt: skip
    return out


def summarise(episodes: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Standing and crawling keyframes over some episodes: counts, the kinds of the standing ones, mean speed."""
    kinds = [k for e in episodes for k in e["kind"]]
    speeds = np.asarray([v for e in episodes for v in e["speed"]], dtype=float)
    reach = [r for e in episodes for r, k in zip(e["reach"], e["kind"], strict=True) if k is not None]
    standing = [k for k in kinds if k is not None]
    row: dict[str, Any] = {"episodes": len(episodes), "keyframes": len(kinds), "standing": len(standing),
                           "collisions": int(sum(e["collision"] for e in episodes)),
                           "timeouts": int(sum(e["timeout"] for e in episodes))}  # fmt: skip
    row["standing_share"] = len(standing) / len(kinds) if kinds else float("nan")
    for kind in KINDS:
        row[kind] = standing.count(kind)
    row["plan_stands"] = int(sum(r < PLAN_STANDS for r in reach))
    row["mean_speed"] = float(speeds.mean()) if len(speeds) else float("nan")
    row["crawl_share"] = float((speeds < CRAWL).mean()) if len(speeds) else float("nan")
    row["crawling_episodes"] = int(sum(np.mean(np.asarray(e["speed"]) < CRAWL) >= CRAWL_EPISODE
                                       for e in episodes if e["speed"]))  # fmt: skip
    return row


def only_one_times_out(a: Sequence[Mapping[str, Any]], b: Sequence[Mapping[str, Any]]) -> dict[str, list[int]]:
    """Episode seeds (per family, as 'family:seed') where neither collides and exactly one of a, b times out."""
    by_b = {(e["family"], e["seed"]): e for e in b}
    out: dict[str, list] = {"a": [], "b": []}
    for e in a:
        other = by_b.get((e["family"], e["seed"]))
        if other is None or e["collision"] or other["collision"] or e["timeout"] == other["timeout"]:
            continue
        out["a" if e["timeout"] else "b"].append(f"{e['family']}:{e['seed']}")
    return out


COLUMNS = ("episodes", "col", "time-outs", "keyframes", "mean speed m/s", f"below {CRAWL:g} m/s %",
           "crawling episodes", "standing %", "queued %", "crossing %", "clear %", "plan stands %")  # fmt: skip


def _row_cells(r: Mapping[str, Any]) -> str:
    stand = max(r["standing"], 1)
    kinds = " | ".join(f"{100 * r[k] / stand:.0f}" for k in KINDS)
    return (f"{r['episodes']} | {r['collisions']} | {r['timeouts']} | {r['keyframes']} | {r['mean_speed']:.2f} | "
            f"{100 * r['crawl_share']:.0f} | {r['crawling_episodes']} | {100 * r['standing_share']:.1f} | {kinds} | "
            f"{100 * r['plan_stands'] / stand:.0f}")  # fmt: skip


def report(result: dict[str, Any]) -> list[str]:
    """Fill `result` (checkpoints, families, seeds, ego, episodes per model, command, commits, seconds) with its rows
    and return the markdown lines."""
    names = list(result["episodes"])
    per, families, seeds = result["episodes"], result["families"], result["seeds"]
    result["rows"] = {n: {"all": summarise(per[n]), **{f: summarise([e for e in per[n] if e["family"] == f])
                                                       for f in families}} for n in names}  # fmt: skip
    head = "| family | model | "
    lines = ["# Where a planner stands or crawls: closed-loop keyframes where the ego is slow", "",
             f"Episode seeds {seeds[0]}-{seeds[-1]} per family, ego `{result['ego']}`, rescoring on. Crawling: "
             f"speed < {CRAWL:g} m/s (a crawling episode spends >= {100 * CRAWL_EPISODE:.0f} % of its keyframes so). "
             f"Standing: speed < {STAND} m/s, then queued (an agent within {QUEUE:g} m ahead in the lane), "
             f"crossing (something crossing or a vulnerable road user within {CROSS_AHEAD:g} m ahead, "
             f"{CROSS_SIDE:g} m aside) or clear (neither); `plan stands`: the plan covers < {PLAN_STANDS:g} m in "
             "3 s. The kinds and `plan stands` are shares of the standing keyframes.", "",
             head + " | ".join(COLUMNS) + " |", "|---|---|" + "---|" * len(COLUMNS)]  # fmt: skip
    for family in ["all", *families]:
        lines += [f"| {family} | {n} | {_row_cells(result['rows'][n][family])} |" for n in names]
    if len(names) >= 2:
        a, b = names[0], names[1]
        pairs = only_one_times_out(per[a], per[b])
        result["only_one_times_out"] = pairs
        lines += ["", f"## Seeds where neither collides and only one times out ({a}: {len(pairs['a'])}, "
                  f"{b}: {len(pairs['b'])})", "", "| who times out | model | " + " | ".join(COLUMNS) + " |",
                  "|---|---|" + "---|" * len(COLUMNS)]  # fmt: skip
        result["only_one_rows"] = {}
        for who, label in (("a", a), ("b", b)):
            keys = set(pairs[who])
            for n in (a, b):
                chosen = [e for e in per[n] if f"{e['family']}:{e['seed']}" in keys]
                if chosen:
                    result["only_one_rows"][f"{label} times out/{n}"] = summarise(chosen)
                    lines.append(f"| {label} | {n} | {_row_cells(summarise(chosen))} |")
        listed = {who: ", ".join(pairs[who]) or "none" for who in ("a", "b")}
        lines += ["", f"Seeds: {a} only: {listed['a']}; {b} only: {listed['b']}."]
    lines += [
        "",
        f"Code (gamead) at `{result['commit']}`, this script at `{result['script_commit']}`; command: "
        f"`{result['command']}` ({result['seconds']:.0f} s of driving, {result.get('workers', 1)} workers).",
    ]
    if result.get("reported_by"):
        lines.append(f"Report rebuilt from the episodes by `{result['reported_by']}`.")
    return lines


def main(argv: list[str] | None = None) -> int:
    from closed_loop_trace import probe_args
    from report_io import checkout_commit, write_results

    from gamead.study.report import code_commit

    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--from-json"]:  # rebuild the report from a run's episodes, driving nothing
        if len(argv) != 2 or not Path(argv[1]).is_file():
            print("stall_probe.py: error: --from-json: expected one existing OUT.json", file=sys.stderr)
            return 2
        result = json.loads(Path(argv[1]).read_text())
        result["reported_by"] = "python " + " ".join(sys.argv)
        write_results(Path(argv[1]).with_suffix(""), result, report(result))
        return 0
    try:
        from gamead.workers import worker_pool
    except ImportError:  # a study checkout older than gamead.workers: a plain spawn pool
        import concurrent.futures as cf
        import multiprocessing

        def worker_pool(workers: int) -> cf.ProcessPoolExecutor:
            return cf.ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))

    args = probe_args(__doc__, argv, "stall_probe.py", "the first two are compared pair by pair")
    if args is None:
        return 2
    start = time.perf_counter()
    seeds = list(range(args.seed, args.seed + args.episodes))
    jobs = {(c, f, i): (c, f, seeds[i :: args.workers], args.ego)
            for c in args.checkpoints for f in args.families for i in range(args.workers)}  # fmt: skip
    with worker_pool(args.workers) as pool:
        done = {key: pool.submit(trace_episodes, *job) for key, job in jobs.items()}
        traced = {key: future.result() for key, future in done.items()}
    names = [Path(c).parent.name for c in args.checkpoints]
    per = {n: sorted((e for (c, _, _), eps in traced.items() if Path(c).parent.name == n for e in eps),
                     key=lambda e: (e["family"], e["seed"])) for n in names}  # fmt: skip
    result: dict[str, Any] = {"checkpoints": args.checkpoints, "families": args.families, "seeds": seeds,
                              "ego": args.ego, "episodes": per, "command": "python " + " ".join(sys.argv),
                              "commit": code_commit(), "script_commit": checkout_commit(), "workers": args.workers,
                              "seconds": time.perf_counter() - start}  # fmt: skip
    write_results(Path(args.out), result, report(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
