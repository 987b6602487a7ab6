"""What the camera study's two parts share (gamead/study/camera.py: stage-1 perception; camera_planning.py:
planning): the stage-1 variants and where every model's run lives."""

from __future__ import annotations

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
