"""Measure the world per family: seconds per keyframe of recording and of closed loop, and how crowded a keyframe is.

    SDL_VIDEODRIVER=offscreen OMP_NUM_THREADS=1 .venv/bin/python -m experiments.world.world_stats --episodes 4 \
        --out results/world_stats_after.json [--families city intersection] [--density 1.0]

Per family and seeded episode (seeds 50000 + i, disjoint from the tests' and the validation's):

- record: what `gamead record` does for one scene without cameras (an expert episode, then `World.frames`), and the
  same with the six cameras at 352 x 128; seconds per keyframe of each.
- closed loop: `gamead.sim.closed_loop.run_episode` with the expert planner and the PID ego (scored); seconds per
  keyframe.
- crowd: over every recorded keyframe, the number of annotated boxes within 50 m (Euclidean, ego frame) and their
  class histogram (AGENT_CLASSES).

Timings are wall seconds on whatever machine runs this (2 shared CPU cores here); they are printed and stored with
the machine's load average so before/after runs can be judged side by side.

    .venv/bin/python -m experiments.world.world_stats --report   # results/world_stats.md from the JSON files below

--report composes results/world_stats.md from results/world_stats_{before,before_paired,after,density1}.json and the
100-episode closed-loop summaries in results/world_validation/ (whatever of them exists). before_paired and after
are measured in pairs, family by family (commit 9ab801d's world in a worktree, then this one), so both see the same
machine load.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from gamead.sim import closed_loop as cl
from gamead.sim.planners import planner_factory
from gamead.types import AGENT_CLASSES
from gamead.world import expert as expert_lib
from gamead.world.families import FAMILIES, family_config
from gamead.world.world import World

SEED0 = 50000
"""First world seed of the measurement episodes."""
RADIUS = 50.0
"""Boxes within this many metres of the ego are counted."""


def crowd(frames) -> tuple[list[int], dict[str, int]]:
    """Per keyframe, the boxes within RADIUS of the ego; and their class histogram over all keyframes."""
    counts, hist = [], dict.fromkeys(AGENT_CLASSES, 0)
    for f in frames:
        near = np.linalg.norm(f.agent_boxes[:, :2], axis=1) <= RADIUS
        counts.append(int(near.sum()))
        for c in f.agent_class[near]:
            hist[AGENT_CLASSES[int(c)]] += 1
    return counts, hist


def measure_family(family: str, episodes: int, overrides: dict) -> dict:
    """Recording (without and with cameras) and closed-loop timings and the crowd of one family."""
    cfg = family_config(family, **overrides)
    rec_s = rec_cam_s = 0.0
    rec_k = 0
    counts: list[int] = []
    hist = dict.fromkeys(AGENT_CLASSES, 0)
    for i in range(episodes):
        world = World(cfg)
        start = time.perf_counter()
        expert_lib.run_episode(world, expert_lib.Expert(), SEED0 + i)
        frames = world.frames(f"{family}-{i}")
        rec_s += time.perf_counter() - start
        start = time.perf_counter()
        world.frames(f"{family}-{i}", cameras=True)
        rec_cam_s += time.perf_counter() - start
        rec_k += len(frames)
        c, h = crowd(frames)
        counts += c
        hist = {k: hist[k] + h[k] for k in hist}
    loop = cl.ClosedLoopConfig(planner="expert", family=family, out="/tmp", ego="pid", world_overrides=overrides)
    world = cl.make_world(loop)
    planner = planner_factory("expert")(world)
    loop_s, loop_k, collisions = 0.0, 0, {}
    for i in range(episodes):
        record = cl.run_episode(world, planner, SEED0 + i, loop)
        loop_s += record["seconds"]
        loop_k += record["keyframes"]
        if record["collided_with"]:
            collisions[record["collided_with"]] = collisions.get(record["collided_with"], 0) + 1
    arr = np.asarray(counts, dtype=np.float64)
    return {
        "episodes": episodes,
        "keyframes": rec_k,
        "record_s_per_keyframe": rec_s / max(rec_k, 1),
        "record_cameras_s_per_keyframe": (rec_s + rec_cam_s) / max(rec_k, 1),
        "closed_loop_s_per_keyframe": loop_s / max(loop_k, 1),
        "closed_loop_collisions": collisions,
        "agents_within_50m": {
            "mean": float(arr.mean()),
            "median": float(np.median(arr)),
            "p90": float(np.percentile(arr, 90)),
            "max": int(arr.max()),
        },
        "class_histogram": hist,
    }


def interleaved(families: Sequence[str], episodes: int) -> dict:
    """Record and closed-loop seconds per keyframe of several families, alternating family by family within each seed
    in one process, so that all of them see the same machine load (seeds 60000 + i)."""
    totals = {f: {"record_s": 0.0, "record_k": 0, "loop_s": 0.0, "loop_k": 0} for f in families}
    for i in range(episodes):
        for family in families:
            t = totals[family]
            world = World(family_config(family))
            start = time.perf_counter()
            expert_lib.run_episode(world, expert_lib.Expert(), 60000 + i)
            t["record_k"] += len(world.frames(f"{family}-{i}"))
            t["record_s"] += time.perf_counter() - start
            loop = cl.ClosedLoopConfig(planner="expert", family=family, out="/tmp", ego="pid")
            world = cl.make_world(loop)
            record = cl.run_episode(world, planner_factory("expert")(world), 60000 + i, loop)
            t["loop_s"] += record["seconds"]
            t["loop_k"] += record["keyframes"]
    out = {}
    for f, t in totals.items():
        out[f] = {"record_s_per_keyframe": t["record_s"] / t["record_k"], "keyframes": t["record_k"]}
        out[f]["closed_loop_s_per_keyframe"] = t["loop_s"] / t["loop_k"]
    return out


def format_table(stats: dict) -> str:
    lines = [
        "| family | keyframes | record s/kf | +cameras s/kf | closed loop s/kf | within 50 m mean / median / p90 |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for family, s in stats["families"].items():
        a = s["agents_within_50m"]
        lines.append(
            f"| {family} | {s['keyframes']} | {s['record_s_per_keyframe']:.3f} | "
            f"{s['record_cameras_s_per_keyframe']:.3f} | {s['closed_loop_s_per_keyframe']:.3f} | "
            f"{a['mean']:.1f} / {a['median']:.0f} / {a['p90']:.0f} |"
        )
    lines += ["", "| family | " + " | ".join(AGENT_CLASSES) + " |", "| --- |" + " --- |" * len(AGENT_CLASSES)]
    for family, s in stats["families"].items():
        total = max(sum(s["class_histogram"].values()), 1)
        share = [f"{100.0 * s['class_histogram'][c] / total:.1f}" for c in AGENT_CLASSES]
        lines.append(f"| {family} | " + " | ".join(share) + " |")
    return "\n".join(lines)


VALIDATION = Path("results/world_validation")
NUSCENES_BOXES_PER_KEYFRAME = 35
"""nuScenes: about 1.4 M annotated boxes in about 40 k keyframes (the figures issue 15 quotes)."""


def _load(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.is_file() else None


def _episode_means(path: Path) -> tuple[int, dict[str, float]] | None:
    """(episodes, mean score) from a closed-loop episode file, for runs that have no summary yet."""
    files = sorted(path.parent.glob(path.stem + "*.jsonl"))
    if not files:
        return None
    rows = [json.loads(line) for f in files for line in f.read_text().splitlines() if line.strip()]
    rows = [r for r in rows if r.get("status") == "ok"]
    keys = ("collision", "collision_vehicle", "collision_pedestrian", "collision_static", "route_completion")
    means = {k: float(np.mean([r[k] for r in rows])) * (1.0 if k == "route_completion" else 100.0) for k in keys}
    means["success"] = 100.0 * float(np.mean([r["success"] for r in rows]))
    means["driving_score"] = float(np.mean([r["driving_score"] for r in rows]))
    return len(rows), means


def _validation_row(name: str, folder: Path, family: str, this_code: str) -> str:
    run = _load(folder / f"episodes_expert_{family}_pid.run.json")
    code = (run or {}).get("identity", {}).get("code", "?")
    if code == this_code:
        code += " (this code)"
    s = _load(folder / f"closed_loop_expert_{family}_pid.json")
    if s is not None:
        m = {k: v["mean"] for k, v in s["scores"].items()}
        done = f"{s['scores']['collision']['n']} of {s['expected']}"
    else:
        partial = _episode_means(folder / f"episodes_expert_{family}_pid.jsonl")
        if partial is None:
            return f"| {name} | not run | | | | | |"
        done, m = f"{partial[0]} of 100 (stopped)", partial[1]
    return (
        f"| {name} | {done} | {m['collision']:.1f} ({m['collision_vehicle']:.1f} / {m['collision_pedestrian']:.1f} / "
        f"{m['collision_static']:.1f}) | {m['route_completion']:.1f} | {m['success']:.1f} | {m['driving_score']:.1f} | "
        f"{code} |"
    )


def validation_table() -> str:
    lines = [
        "| family | episodes | collision % (vehicle / pedestrian / static) | route completion % | success % | DS | "
        "driving code |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    this_code = cl.code_fingerprint()
    lines += [_validation_row(f, VALIDATION, f, this_code) for f in FAMILIES]
    for name, folder in (
        ("city at ccdfe33 (the new mix; crossers blind to turning cars)", "city_ccdfe33"),
        ("city, before ccdfe33 (the older mix: more pedestrians, no roadside barriers)", "city_before_ccdfe33"),
        ("city, first run (before crossers stop for a standing ego)", "city_first_run"),
    ):
        lines.append(_validation_row(name, VALIDATION / folder, "city", this_code))
    return "\n".join(lines)


def speed_table(before: dict, after: dict) -> str:
    lines = [
        "| family | record s/kf before / after | +cameras s/kf before / after | closed loop s/kf before / after |",
        "| --- | --- | --- | --- |",
    ]
    for family, a in after["families"].items():
        # the city is the intersection with the crowd: its "before" is the intersection, measured beside it
        b = before["families"]["intersection" if family == "city" and family not in before["families"] else family]
        ref = " (before: intersection)" if family == "city" else ""
        lines.append(
            f"| {family}{ref} | {b['record_s_per_keyframe']:.3f} / {a['record_s_per_keyframe']:.3f} | "
            f"{b['record_cameras_s_per_keyframe']:.3f} / {a['record_cameras_s_per_keyframe']:.3f} | "
            f"{b['closed_loop_s_per_keyframe']:.3f} / {a['closed_loop_s_per_keyframe']:.3f} |"
        )
    return "\n".join(lines)


def _section(title: str, stats: dict) -> list[str]:
    episodes = next(iter(stats["families"].values()))["episodes"]
    head = f"load average {stats['load_average'][0]:.1f}; {episodes} episodes per family, seeds {SEED0}+"
    return [f"## {title}", "", head, "", format_table(stats), ""]


NOTES = """## Notes

- Crowd counts: every annotated box of a keyframe within 50 m (Euclidean) of the ego; the family's recorded frames
  (expert drive, exact ego). nuScenes' own figure counts all annotated boxes of a keyframe (its annotations reach
  about that far); we found no published per-class share of nuScenes' boxes that we could check here, so none is
  quoted. Since ccdfe33 the city's streets carry rows of roadside barriers with cones (off the lane), fewer walkers
  and crossers and more parked vehicles: before it, pedestrians were 48 % of the city's boxes and barriers and cones
  together 1.3 %, so the mix did not match nuScenes' description (most boxes parked cars, pedestrians, cones and
  barriers).
- Timings are wall seconds on 2 CPU cores. The paired table (2026-12-21) ran each family's old world (commit
  9ab801d, in a worktree) and this one at the same time, one core each, with nothing else running (load 1.1-2.1
  from the pair itself); the other tables ran at other times and loads (the same density-0 intersection world took
  0.195 s/kf at load 0.7 and 0.49-0.54 s/kf at load 4), so compare within a row of the paired table only.
- The four highway-env families at density 0 produced frames identical to commit 9ab801d (checked for 12-keyframe
  expert episodes of every family) until commit a18326f: since then IDM traffic never drives backwards or jitters
  while it yields (highway.ForwardIDM), the junction's right of way is regulation.JunctionRules (intersection,
  city), and the expert's continuation candidate starts at the ego's own state (8e6d42c), so every family's traffic
  and expert differ from 9ab801d.
- The "After" crowd and speed tables were measured at ccdfe33 (the new mix); 7e59a95 then made careful crossers
  wait for cars heading for their crosswalk (turning cars), which changes when crossers cross, not how many there
  are.
- Validation: `gamead closed-loop --planner expert --family F --episodes 100 --ego pid --seed 20000 --out
  results/world_validation`; raw episodes beside the summaries. "driving code" is the run's code fingerprint
  (docs/reliability.md). The four highway-env families were validated at 167d12ba3626f7b7; what changed in the
  driving code since (the city mix, the crossers' gap rule, the collision partner's class) acts on the crowd only,
  which is empty at their default density 0, and on which class a collision is given, not whether it happens.
"""


def report(out: Path = Path("results/world_stats.md")) -> None:
    """Write results/world_stats.md from the measured JSON files (see the module docstring)."""
    stats = {
        name: _load(Path(f"results/world_stats_{name}.json"))
        for name in ("before", "before_paired", "after", "density1")
    }
    parts = ["# The world's crowd (issue 15): measured", ""]
    titles = {
        "before": "Before the crowd (commit 9ab801d)",
        "after": "After, default densities (city 1, the other families 0)",
        "density1": "After, every family at density 1 (older code: before a18326f and the city mix of ccdfe33)",
    }
    for name, title in titles.items():
        if stats[name]:
            parts += _section(title, stats[name])
    parts += [
        f"nuScenes (published): about {NUSCENES_BOXES_PER_KEYFRAME} annotated boxes per keyframe (1.4 M boxes in 40 k "
        "keyframes), ten classes, most of them parked cars, pedestrians, cones and barriers.",
        "",
    ]
    if stats["before_paired"] and stats["after"]:
        parts += ["## Speed before and after, measured in pairs (same load)", ""]
        parts += [speed_table(stats["before_paired"], stats["after"]), ""]
    parts += ["## Expert in closed loop, PID ego, 100 seeded episodes per family (seeds 20000-20099)", ""]
    parts += [validation_table(), ""]
    parts += [NOTES]
    out.write_text("\n".join(parts) + "\n")
    print(f"wrote {out}")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--families", nargs="+", default=list(FAMILIES), choices=FAMILIES)
    parser.add_argument("--density", type=float, default=None, help="WorldConfig.density (default: the family's)")
    parser.add_argument("--out", type=Path, default=Path("results/world_stats_after.json"))
    parser.add_argument("--report", action="store_true", help="write results/world_stats.md from the JSON files")
    parser.add_argument("--interleave", action="store_true", help="time --families alternately (same load)")
    args = parser.parse_args(argv)
    if args.interleave:
        result = {
            "load_average": os.getloadavg(),
            "episodes": args.episodes,
            "families": interleaved(args.families, args.episodes),
        }
        args.out.write_text(json.dumps(result, indent=1) + "\n")
        print(json.dumps(result, indent=1))
        return 0
    if args.report:
        report()
        return 0
    overrides = {} if args.density is None else {"density": args.density}
    stats = {"load_average": os.getloadavg(), "seed0": SEED0, "overrides": overrides, "families": {}}
    for family in args.families:
        stats["families"][family] = measure_family(family, args.episodes, overrides)
        print(family, json.dumps(stats["families"][family]), flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(stats, indent=1) + "\n")
    print(format_table(stats))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
