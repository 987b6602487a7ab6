"""Benchmark: where a camera keyframe of the closed loop spends its time, today's loop against the loop before the
right-of-way speed-up, in one run; and what batching several episodes into one model forward would save per episode.

A camera model (the preset's stage 2, seed 0, untrained: the time does not depend on the weights) drives one seeded
episode of the family through `gamead.sim.closed_loop.run_episode`, twice on the same seed:

- **before**: the junction's right-of-way check as highway-env makes it, both vehicles' predictions again for every
  pair (the world's code before `regulation.Predictions`);
- **today**: the check with one prediction per vehicle.

Each keyframe's wall time is split into the world step (physics, traffic, the right-of-way check, the frame's
labels), the cameras' rendering and the model's forward. Then the episode's rendered frames are planned again in
batches of --batch episodes' frames (one forward for several episodes, as a vector environment would) and the model
time per frame is compared with batch 1. Prints ms per keyframe per part for both loops, the ratio, and the batched
forward's ms per frame against batch 1.

    OMP_NUM_THREADS=1 .venv/bin/python bench/camera_keyframe.py [--preset tiny-camera] [--size 176 64]
        [--family city] [--keyframes 12] [--batch 4]
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import torch
from highway_env.road.regulation import RegulatedRoad

from gamead.config import get_config
from gamead.model import build_model
from gamead.perception.sparse_perception import with_stage
from gamead.sim import closed_loop as cl
from gamead.sim.planners import CheckpointPlanner, world_cameras
from gamead.types import collate
from gamead.world import regulation

PARTS = ("world step", "rendering", "model")


def per_pair(v1: Any, v2: Any, predictions: regulation.Predictions) -> bool:
    """The check before the speed-up: highway-env predicts both vehicles again for this pair."""
    return bool(RegulatedRoad.is_conflict_possible(v1, v2))


def timed(fn: Callable, bucket: list[float]) -> Callable:
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        out = fn(*args, **kwargs)
        bucket.append(time.perf_counter() - start)
        return out

    return wrapper


def drive(model: Any, size: tuple[int, int], family: str, keyframes: int, seed: int) -> tuple[dict, list, dict]:
    """One episode: ({part: seconds per keyframe}, the planned frames with their cameras, the record)."""
    cfg = cl.ClosedLoopConfig(planner="camera", family=family, out="unused", ego="pid",
                              world_overrides={"episode_keyframes": keyframes})  # fmt: skip
    world = cl.make_world(cfg)
    planner = CheckpointPlanner(model, world_cameras(world, *size))
    times: dict[str, list[float]] = defaultdict(list)
    frames: list = []
    render = planner.cameras

    def cameras(frame: Any) -> Any:
        start = time.perf_counter()
        out = render(frame)  # type: ignore[misc]
        times["rendering"].append(time.perf_counter() - start)
        frames.append(dataclasses.replace(frame, cameras=out))
        return out

    planner.cameras = cameras
    planner.model = timed(model, times["model"])  # type: ignore[assignment]
    world.step = timed(world.step, times["world step"])  # type: ignore[method-assign]
    record = cl.run_episode(world, planner, seed, cfg)
    steps = len(times["world step"])
    return {part: sum(times[part]) / steps for part in PARTS}, frames, record


def batched_ms(model: Any, frames: list, batch: int) -> tuple[float, float]:
    """(ms per frame at batch 1, ms per frame at `batch`): the same frames, each slot starting its memory."""

    def run(size: int) -> float:
        start = time.perf_counter()
        with torch.no_grad():
            for i in range(0, len(frames) - size + 1, size):
                model(collate(frames[i : i + size], is_first=[True] * size), None)
        return 1000.0 * (time.perf_counter() - start) / (len(frames) // size * size)

    run(1)  # warm up
    return run(1), run(batch)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="tiny-camera")
    parser.add_argument("--size", type=int, nargs=2, default=[176, 64], metavar=("W", "H"))
    parser.add_argument("--family", default="city")
    parser.add_argument("--seed", type=int, default=40003)
    parser.add_argument("--keyframes", type=int, default=12)
    parser.add_argument("--batch", type=int, default=4)
    args = parser.parse_args()
    torch.manual_seed(0)
    cfg = with_stage(get_config(args.preset), 2).replace(camera__image_width=args.size[0],
                                                         camera__image_height=args.size[1])  # fmt: skip
    model = build_model(cfg).eval()
    size = (args.size[0], args.size[1])
    drive(model, size, args.family, 2, args.seed)  # warm up imports and caches
    today_fn = regulation.conflict_possible
    regulation.conflict_possible = per_pair  # type: ignore[assignment]
    before, _, rec_before = drive(model, size, args.family, args.keyframes, args.seed)
    regulation.conflict_possible = today_fn
    today, frames, rec_today = drive(model, size, args.family, args.keyframes, args.seed)
    same = {k: v for k, v in rec_before.items() if k != "seconds"} == {k: v for k, v in rec_today.items()
                                                                        if k != "seconds"}  # fmt: skip
    print(f"{args.preset} stage 2 at {size[0]} x {size[1]}, {args.family} seed {args.seed}, {len(frames)} keyframes "
          f"(the two episodes' records {'agree' if same else 'DIFFER'})")  # fmt: skip
    print(f"{'part':<12}{'before ms':>11}{'today ms':>10}")
    for part in PARTS:
        print(f"{part:<12}{1000 * before[part]:>11.1f}{1000 * today[part]:>10.1f}")
    total_before, total_today = sum(before.values()), sum(today.values())
    print(f"{'keyframe':<12}{1000 * total_before:>11.1f}{1000 * total_today:>10.1f}   "
          f"speed-up {total_before / total_today:.2f}x")  # fmt: skip
    one, many = batched_ms(model, frames, args.batch)
    print(f"model forward per frame: batch 1 {one:.1f} ms, batch {args.batch} {many:.1f} ms ({one / many:.2f}x)")
    if not same:
        raise SystemExit("camera_keyframe: the two loops' episodes differ")


if __name__ == "__main__":
    main()
