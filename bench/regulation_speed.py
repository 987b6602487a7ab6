"""Benchmark: the junction's right-of-way check (regulation.JunctionRules) with each vehicle's prediction made once per
check, against highway-env's per-pair predictions, on the same road states.

highway-env's RegulatedRoad.is_conflict_possible predicts both vehicles of every pair again (each prediction a deep copy
of the whole road), so one check costs n (n - 1) predictions for n vehicles; `regulation.Predictions` makes n, and again
only after a vehicle was made to yield. A seeded episode of the family runs with the ego standing (so that traffic
gathers at the junction); at each keyframe both checks run on the same road state, their conflicting pairs must agree,
and each is timed (best of --repeats). Prints ms per check for both, the ratio, and the vehicles per check.

    OMP_NUM_THREADS=1 .venv/bin/python bench/regulation_speed.py [--family city] [--keyframes 12] [--repeats 3]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from highway_env.road.regulation import RegulatedRoad

from gamead.world import regulation
from gamead.world.families import family_config
from gamead.world.world import World


def per_pair(vehicles: list) -> list[bool]:
    """highway-env's check: both predictions made again for every pair."""
    return [bool(RegulatedRoad.is_conflict_possible(a, b)) for i, a in enumerate(vehicles) for b in vehicles[i + 1 :]]


def cached(vehicles: list) -> list[bool]:
    """The check JunctionRules runs: one prediction per vehicle."""
    predictions = regulation.Predictions()
    return [regulation.conflict_possible(a, b, predictions) for i, a in enumerate(vehicles) for b in vehicles[i + 1 :]]


def best_of(fn, vehicles: list, repeats: int) -> tuple[float, list[bool]]:
    times, result = [], []
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn(vehicles)
        times.append(time.perf_counter() - start)
    return min(times), result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--family", default="city", help="a family with a junction: city or intersection")
    parser.add_argument("--seed", type=int, default=40003)
    parser.add_argument("--keyframes", type=int, default=12)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    world = World(family_config(args.family))
    world.reset(args.seed)
    old_s, new_s, counts = [], [], []
    for _ in range(args.keyframes):
        world.step(np.zeros((6, 2)))
        vehicles = list(world.road.vehicles)
        t_old, want = best_of(per_pair, vehicles, args.repeats)
        t_new, got = best_of(cached, vehicles, args.repeats)
        if got != want:
            raise SystemExit("regulation_speed: the cached check disagrees with highway-env's")
        old_s.append(t_old)
        new_s.append(t_new)
        counts.append(len(vehicles))
    old, new = 1000 * float(np.mean(old_s)), 1000 * float(np.mean(new_s))
    print(f"{args.family}, seed {args.seed}, {args.keyframes} keyframes, {np.mean(counts):.1f} vehicles per check "
          f"(the same conflicting pairs at every keyframe)")  # fmt: skip
    print(f"highway-env per-pair predictions (baseline): {old:8.2f} ms per check")
    print(f"one prediction per vehicle (JunctionRules):  {new:8.2f} ms per check")
    print(f"speed-up: {old / new:.1f}x")


if __name__ == "__main__":
    main()
