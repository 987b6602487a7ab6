"""What the camera study's two parts share (gamead/study/camera.py: stage-1 perception; camera_planning.py:
planning): the stage-1 variants, where every model's run lives, and the report's small readers and formatters."""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

CAMERA_VARIANTS: dict[str, tuple[tuple[str, Any], ...]] = {
    "rta_off": (("modules__rta", None),),
    "rta": (),
    "rta_bidir": (("modules__rta__bidirectional", True),),
}
"""The perception variants: RTA off (the SparseDrive baseline's perception), the preset's RTA (unidirectional, the
paper's), and the bidirectional ablation."""
REFERENCE = "rta_off"


def camera_run_dir(cfg: Any, name: str, seed: int) -> Path:
    """OUT/models/<name>-seed<seed>: the run of a stage-1 variant or a planner (a CameraStudyConfig `cfg`)."""
    return cfg.root / "models" / f"{name}-seed{seed}"


def read_json(path: Path) -> Any:
    """A JSON file's content, None when it does not exist (a task not run yet)."""
    return json.loads(path.read_text()) if path.is_file() else None


def finite_mean(values: Iterable[float | None]) -> float | None:
    """The mean of the finite values (None and NaN, e.g. a class without GT, left out); None when there are none."""
    finite = [float(v) for v in values if v is not None and math.isfinite(v)]
    return sum(finite) / len(finite) if finite else None


def cell(value: float | None, digits: int = 3, signed: bool = False) -> str:
    """A table cell: the number to `digits` places (with its sign when `signed`), "—" when missing or not finite."""
    if value is None or not math.isfinite(value):
        return "—"
    return f"{value:+.{digits}f}" if signed else f"{value:.{digits}f}"


def store_resolution(data: str) -> tuple[int, int] | None:
    """(width, height) of a world camera store's images (dataset.json's `resolution`), None when it says none."""
    meta_path = Path(data) / "dataset.json"
    meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
    resolution = meta.get("resolution")
    return (int(resolution[0]), int(resolution[1])) if resolution and meta.get("cameras") else None
