"""Probe: what limits a camera model's detection, band by band of range, on the camera study's held-out scenes.

For each checkpoint (a camera model, stage 1 or 2) the script walks the held-out scenes with the memory carried, as
`gamead eval` does, and reports:

- vehicle and car AP (gamead.metrics.center_ap) counting boxes within 10, 20 and 30 m;
- per band of GT range (0-10, 10-20, 20-30 m): the share of GT boxes found within 4 m by one of the frame's 50
  highest-scoring predictions of the class, and the found boxes' median radial (depth) and tangential (bearing)
  error and score (center_ap.errors_by_range);
- how tall a 1.5 m car stands in the front camera at the band's middle (pixels, from the store's intrinsics), the
  input a detector has to place it from.

The held-out scenes are the camera study's test split (gamead.study.plan.split_scenes with the same per-family
counts), optionally the first --scenes-per-family of each family to keep the run short; --scenes names others (the
training scenes of an overfitting probe, say).

    OMP_NUM_THREADS=1 .venv/bin/python -m experiments.camera.camera_detection_errors --data runs/camera/world \
        --checkpoints runs/camera2/models/rta-seed0/checkpoint.pt ... [--scenes-per-family 2] \
        [--out results/camera_detection_errors]
"""

from __future__ import annotations

import argparse
import itertools
import shlex
import sys
import time
from pathlib import Path
from typing import Any

from gamead.io import checkout_commit, write_results
from gamead.metrics.center_ap import RANGE_BANDS

RANGES = RANGE_BANDS[1:]
"""The AP is counted within each band's outer edge."""
CAR_HEIGHT = 1.5


def heldout(data: str, train_per_family: int, val_per_family: int, per_family: int | None) -> list[str]:
    from gamead.study.plan import split_scenes

    test = split_scenes(data, train_per_family, val_per_family)["test"]
    if per_family is None:
        return test
    kept: dict[str, list[str]] = {}
    for scene in test:
        kept.setdefault(scene.rsplit("-", 1)[0], []).append(scene)
    return [s for scenes in kept.values() for s in scenes[:per_family]]


def car_pixels(data: str, scene: str, ranges: tuple[float, ...]) -> list[float]:
    """Height in pixels of a CAR_HEIGHT m box at each range in the front camera of `scene`'s first frame."""
    from gamead.data.loader import FrameDataset

    cams = FrameDataset(data, [scene], cameras=True)[0].cameras
    front = cams.names.index("CAM_FRONT")
    fy = float(cams.intrinsics[front, 1, 1])
    return [fy * CAR_HEIGHT / r for r in ranges]


def lines(result: dict[str, Any]) -> list[str]:
    out = [
        "# What limits camera detection, by range (experiments/camera/camera_detection_errors.py)", "",
        f"Commit `{result['commit']}`, command `{result['command']}`, {len(result['scenes'])} scenes "
        f"({result['scene_source']}), "
        f"wall time {result['seconds']:.0f} s. Found = one of the frame's 50 best-scoring predictions of the class "
        "within 4 m; radial = depth error, tangential = bearing error (medians over the found boxes).", "",
        "| model | step | vehicle AP ≤10 / ≤20 / ≤30 m | car AP ≤10 / ≤20 / ≤30 m |", "|---|---|---|---|",
    ]  # fmt: skip
    for m in result["models"]:
        veh = " / ".join(f"{m['ap'][str(r)]['vehicle_AP']:.3f}" for r in RANGES)
        car = " / ".join(f"{m['ap'][str(r)]['AP_car']:.3f}" for r in RANGES)
        out.append(f"| {m['checkpoint']} | {m['step']} | {veh} | {car} |")
    out += ["", "| model | band m | car px (front) | GT | found % | radial m | tangential m | score |",
            "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for m in result["models"]:
        for row, px in zip(m["bands"], result["car_pixels"]):
            lo, hi = row["band"]
            out.append(f"| {Path(m['checkpoint']).parent.name} | {lo:.0f}-{hi:.0f} | {px:.1f} | {row['gt']} | "
                       f"{100 * row['found']:.1f} | {row['radial_m']:.2f} | {row['tangential_m']:.2f} | "
                       f"{row['score']:.3f} |")  # fmt: skip
    return out


def _bad(message: str) -> int:
    """One line naming the flag, exit code 2 (as the gamead CLI answers bad input)."""
    print(f"camera_detection_errors.py: error: {message}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="a record store with cameras")
    p.add_argument("--checkpoints", nargs="+", required=True)
    p.add_argument("--train-per-family", type=int, default=40)
    p.add_argument("--val-per-family", type=int, default=2)
    p.add_argument("--scenes-per-family", type=int, default=None, help="first N test scenes of each family")
    p.add_argument("--scenes", nargs="+", default=None, help="these scene ids instead of the test split")
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--out", default="results/camera_detection_errors")
    args = p.parse_args(argv)
    for path in args.checkpoints:
        if not Path(path).is_file():
            return _bad(f"--checkpoints {path}: no such file")
    if not Path(args.data).is_dir():
        return _bad(f"--data {args.data}: no such record store")
    import torch

    from gamead.evaluate import detection_by_range

    torch.set_num_threads(1)
    start = time.perf_counter()
    scenes = args.scenes or heldout(args.data, args.train_per_family, args.val_per_family, args.scenes_per_family)
    if not scenes:
        return _bad(f"--data {args.data}: no held-out scenes")
    mids = tuple((lo + hi) / 2 for lo, hi in itertools.pairwise(RANGE_BANDS))
    result: dict[str, Any] = {
        "commit": checkout_commit(__file__),
        "command": shlex.join(["python", "-m", "experiments.camera.camera_detection_errors", *sys.argv[1:]]),
        "scenes": scenes, "scene_source": "given by --scenes" if args.scenes else "the test split",
        "car_pixels": car_pixels(args.data, scenes[0], mids),
    }  # fmt: skip
    try:
        result["models"] = [detection_by_range(c, args.data, scenes, args.batch_size) for c in args.checkpoints]
    except ValueError as err:
        return _bad(f"--checkpoints {err}")
    result["seconds"] = time.perf_counter() - start
    write_results(args.out, result, lines(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
