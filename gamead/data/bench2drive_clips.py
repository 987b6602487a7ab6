"""Bench2Drive's files as the converter (gamead/data/bench2drive.py) reads them: the clips under a dataroot, their
keyframes split at missing ones, and the annotation files, read and checked (errors name the file)."""

from __future__ import annotations

import gzip
import json
import math
import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from gamead.types import KEYFRAME_DT

FRAME_RATE = 10.0
"""Annotation ticks per second."""
KEYFRAME_STRIDE = round(KEYFRAME_DT * FRAME_RATE)
"""Ticks between keyframes (5: 10 Hz -> 2 Hz)."""
CAMERA_FOLDERS: dict[str, str] = {
    "CAM_FRONT": "rgb_front",
    "CAM_FRONT_RIGHT": "rgb_front_right",
    "CAM_FRONT_LEFT": "rgb_front_left",
    "CAM_BACK": "rgb_back",
    "CAM_BACK_LEFT": "rgb_back_left",
    "CAM_BACK_RIGHT": "rgb_back_right",
}
"""Image folder under camera/ of each sensor id (the sensor ids are our CAMERA_NAMES)."""
ANNO_NAME = re.compile(r"^(\d+)\.json\.gz$")


class Bench2DriveError(ValueError):
    """A clip's file is missing a field, cannot be read, or the dataroot is not a Bench2Drive root; names the file."""


# --- clips and their keyframes ------------------------------------------------------------------------------------


def find_clips(dataroot: str | os.PathLike) -> dict[str, Path]:
    """Clip name -> directory of every clip (a directory holding anno/) at depth 1 or 2 under dataroot, sorted."""
    root = Path(dataroot)
    if not root.is_dir():
        raise FileNotFoundError(f"--dataroot {root}: directory not found")
    found: dict[str, Path] = {}
    for first in sorted(root.iterdir()):
        if not first.is_dir() or first.name.startswith("."):
            continue
        candidates = [first] if (first / "anno").is_dir() else sorted(p for p in first.iterdir() if p.is_dir())
        for clip in candidates:
            if (clip / "anno").is_dir():
                if clip.name in found:
                    raise Bench2DriveError(f"--dataroot {root}: clip name {clip.name} appears twice ({found[clip.name]}"
                                           f" and {clip})")  # fmt: skip
                found[clip.name] = clip
    if not found:
        raise FileNotFoundError(
            f"--dataroot {root}: no Bench2Drive clips found (expected directories <clip>/anno/*.json.gz, directly"
            " under it or one level down)"
        )
    return dict(sorted(found.items()))


def read_clip_list(path: str | os.PathLike, clips: dict[str, Path]) -> list[str]:
    """Clip names listed in a text file (one per line, a name or a path ending in it; '#' comments), checked."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"--clips {path}: file not found")
    names = []
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        name = Path(line).name
        if name not in clips:
            raise ValueError(f"--clips {path}: clip {line!r} is not under the dataroot")
        names.append(name)
    if not names:
        raise ValueError(f"--clips {path}: expected at least one clip name, got none")
    return list(dict.fromkeys(names))


def clip_town(name: str) -> str | None:
    """The town of a clip name (`..._Town03_Route..` -> "Town03"), None if it names none."""
    match = re.search(r"(?:^|_)(Town\d+[A-Za-z0-9]*?)(?:_|$)", name)
    return match.group(1) if match else None


def _present(clip_dir: Path, tick: int, cameras: bool) -> bool:
    if not (clip_dir / "anno" / f"{tick:05d}.json.gz").is_file():
        return False
    return not cameras or all(
        (clip_dir / "camera" / folder / f"{tick:05d}.jpg").is_file() for folder in CAMERA_FOLDERS.values()
    )


def clip_parts(clip_dir: Path, cameras: bool = True) -> list[list[int]]:
    """Keyframe ticks of a clip split at missing keyframes: runs of consecutive present keyframes, in time order.

    Keyframes are the ticks first + k * KEYFRAME_STRIDE (first = the lowest annotated tick). A keyframe is present
    when its annotation (and, with `cameras`, each of its six images) exists.
    """
    ticks = sorted(int(m.group(1)) for p in (clip_dir / "anno").iterdir() if (m := ANNO_NAME.match(p.name)))
    if not ticks:
        raise Bench2DriveError(f"{clip_dir / 'anno'}: no annotation files (<tick:05d>.json.gz)")
    missing = [f for f in CAMERA_FOLDERS.values() if cameras and not (clip_dir / "camera" / f).is_dir()]
    if missing:  # not "every keyframe absent", which would convert nothing and say nothing
        raise Bench2DriveError(f"{clip_dir / 'camera'}: camera folders {missing} missing (expected one per camera: "
                               f"{list(CAMERA_FOLDERS.values())})")  # fmt: skip
    parts: list[list[int]] = []
    current: list[int] = []
    for tick in range(ticks[0], ticks[-1] + 1, KEYFRAME_STRIDE):
        if _present(clip_dir, tick, cameras):
            current.append(tick)
        elif current:
            parts.append(current)
            current = []
    if current:
        parts.append(current)
    return parts


def scene_ids(clip: str, parts: Sequence[Sequence[int]]) -> list[str]:
    """Scene id of each part: the clip name for a clip in one part, `<clip>.p<i>` otherwise."""
    return [clip] if len(parts) == 1 else [f"{clip}.p{i}" for i in range(len(parts))]


# --- annotation files ---------------------------------------------------------------------------------------------


def read_annotation(path: Path) -> dict:
    """One anno/*.json.gz as a dict, with the fields the converter reads checked; errors name the file."""
    try:
        with gzip.open(path, "rt", encoding="utf-8") as handle:
            anno = json.load(handle)
    except FileNotFoundError:
        raise
    except (OSError, EOFError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise Bench2DriveError(f"{path}: not a readable gzip JSON annotation ({type(err).__name__}: {err})") from err
    if not isinstance(anno, dict):
        raise Bench2DriveError(f"{path}: expected a JSON object, got {type(anno).__name__}")
    bad = _non_finite(anno)
    if bad is not None:  # Python's JSON reads Infinity and NaN; the store would hold 1.8e308 or NaN
        raise Bench2DriveError(f"{path}: {bad[0]} is {bad[1]}, expected a finite number")
    try:
        _check_annotation(anno)
    except (KeyError, TypeError, IndexError, ValueError) as err:
        raise Bench2DriveError(f"{path}: {err}") from err
    return anno


def _non_finite(node: Any, where: str = "") -> tuple[str, float] | None:
    """(field path, value) of the first infinite or NaN number in a parsed annotation, None when every one is finite."""
    if isinstance(node, float) and not math.isfinite(node):
        return where or "the annotation", node
    if isinstance(node, dict):
        items = ((f"{where}.{k}" if where else str(k), v) for k, v in node.items())
    elif isinstance(node, list):
        items = ((f"{where}[{i}]", v) for i, v in enumerate(node))
    else:
        return None
    for name, value in items:
        found = _non_finite(value, name)
        if found is not None:
            return found
    return None


def _check_annotation(anno: dict) -> None:
    for key in ("speed", "bounding_boxes", "sensors", "command_near"):
        if key not in anno:
            raise KeyError(f"field {key!r} missing")
    boxes = anno["bounding_boxes"]
    if not isinstance(boxes, list) or not boxes or boxes[0].get("class") != "ego_vehicle":
        raise ValueError("bounding_boxes: expected a list starting with the ego_vehicle entry")
    for i, box in enumerate(boxes):
        for key in ("class", "id", "location", "rotation"):
            if key not in box:
                raise KeyError(f"bounding_boxes[{i}].{key} missing")
    if "LIDAR_TOP" not in anno["sensors"] or "location" not in anno["sensors"]["LIDAR_TOP"]:
        raise KeyError("sensors.LIDAR_TOP.location missing")
