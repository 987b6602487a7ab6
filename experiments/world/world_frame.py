"""Make docs/world_frame.png: one keyframe's 6 cameras in the nuScenes layout beside its bird's-eye view.

    .venv/bin/python -m experiments.world.world_frame [--family city] [--seed 0] [--keyframe 10] [--density D] \
        [--hand-made]

By default the scene is a real world keyframe (gamead/world/world.py, driven by the privileged expert); with
--hand-made (or when the world cannot be built) it is render_example.example_scene, a hand-built intersection.
The caption printed and drawn says which.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from gamead.testing.render_example import example_scene
from gamead.types import CameraSet
from gamead.world import cameras, render
from gamead.world.bev import render_bev

LAYOUT = (("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"), ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"))
"""nuScenes viewer layout: front row, then back row."""


def compose_frame(
    cameras: CameraSet, bev: np.ndarray, caption: str, scale: int = 2, extent: float = 40.0
) -> np.ndarray:
    """The 6 cameras in LAYOUT (upscaled `scale` times, nearest) beside the BEV resized to the grid's height, with
    a caption strip below. Returns (H', W', 3) uint8 RGB."""
    index = {name: i for i, name in enumerate(cameras.names)}
    rows = []
    for row in LAYOUT:
        tiles = []
        for name in row:
            tile = cv2.resize(cameras.images[index[name]], None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
            _label(tile, name)
            tiles.append(cv2.copyMakeBorder(tile, 2, 2, 2, 2, cv2.BORDER_CONSTANT, value=(255, 255, 255)))
        rows.append(np.concatenate(tiles, 1))
    grid = np.concatenate(rows, 0)
    side = cv2.resize(bev, (grid.shape[0], grid.shape[0]), interpolation=cv2.INTER_AREA)
    _label(side, f"BEV {2 * extent:g} x {2 * extent:g} m (x forward = up, y left = left)")
    picture = np.concatenate([grid, side], 1)
    strip = np.full((28, picture.shape[1], 3), 255, dtype=np.uint8)
    cv2.putText(strip, caption, (8, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (20, 20, 20), 1, cv2.LINE_AA)
    return np.concatenate([picture, strip], 0)


def _label(tile: np.ndarray, text: str) -> None:
    cv2.putText(tile, text, (7, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 2, cv2.LINE_AA)
    cv2.putText(tile, text, (7, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)


def world_scene(
    family: str, seed: int, keyframe: int, density: float | None = None, extent: float = 40.0
) -> tuple[render.RenderScene, str]:
    """A world keyframe driven by the expert, as a RenderScene, and its caption (the classes within the BEV)."""
    from gamead.types import AGENT_CLASSES
    from gamead.world import expert as expert_lib
    from gamead.world.families import family_config
    from gamead.world.scene import render_scene
    from gamead.world.world import World

    world = World(family_config(family) if density is None else family_config(family, density=density))
    world.reset(seed)
    expert = expert_lib.Expert()
    expert.reset(world)
    for _ in range(keyframe):
        if world.done:
            break
        world.step(expert.plan(world))
    frame = world.observation()
    scene = render_scene(frame, world.geometry, world.config)
    inside = (np.abs(frame.agent_boxes[:, :2]) <= extent).all(1)
    counts = np.bincount(frame.agent_class[inside], minlength=len(AGENT_CLASSES))
    classes = ", ".join(f"{n} {AGENT_CLASSES[c]}" for c, n in enumerate(counts) if n)
    caption = (
        f"world keyframe: family {family} (density {world.config.density:g}), seed {seed}, keyframe {world.keyframe}; "
        f"in the BEV: {classes}"
    )
    return scene, caption


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("docs/world_frame.png"))
    parser.add_argument("--family", default="city")
    parser.add_argument("--density", type=float, default=None, help="WorldConfig.density (default: the family's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--keyframe", type=int, default=10)
    parser.add_argument("--extent", type=float, default=40.0, help="BEV half-size in metres")
    parser.add_argument(
        "--hand-made", action="store_true", help="draw render_example.example_scene instead of the world"
    )
    args = parser.parse_args(argv)
    scene = caption = None
    if not args.hand_made:
        try:
            scene, caption = world_scene(args.family, args.seed, args.keyframe, args.density, args.extent)
        except Exception as err:  # the picture still gets made; the caption says from what
            print(
                f"world keyframe unavailable ({type(err).__name__}: {err}); using the hand-made scene", file=sys.stderr
            )
    if scene is None:
        scene = example_scene(args.seed)
        caption = f"hand-made intersection (render_example.example_scene, seed {args.seed}); render.render at 352x128"
    rig = cameras.nuscenes_rig()
    picture = compose_frame(
        render.render(scene, rig), render_bev(scene, extent=args.extent, size=520, rig=rig), caption, extent=args.extent
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    ok, encoded = cv2.imencode(".png", cv2.cvtColor(picture, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError(f"could not encode {args.out} as PNG")
    args.out.write_bytes(encoded.tobytes())
    print(f"wrote {args.out} ({picture.shape[1]}x{picture.shape[0]}): {caption}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
