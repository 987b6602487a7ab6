"""What the camera study's two parts share (gamead/study/camera.py: stage-1 perception; camera_planning.py:
planning): the study's config and tasks, the stage-1 variants and the planners, where every model's run lives, and
the report's small readers and formatters."""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from gamead.study.plan import require_integers

CAMERA_VARIANTS: dict[str, tuple[tuple[str, Any], ...]] = {
    "rta_off": (("modules__rta", None),),
    "rta": (),
    "rta_bidir": (("modules__rta__bidirectional", True),),
}
"""The perception variants: RTA off (the SparseDrive baseline's perception), the preset's RTA (unidirectional, the
paper's), and the bidirectional ablation."""
REFERENCE = "rta_off"


PLANNER_OFF = (("modules__spa", None), ("modules__mrsa", None), ("modules__rces", None))
PLANNERS: dict[str, tuple[str | None, tuple[tuple[str, Any], ...]]] = {
    "cam_gamead": ("rta", ()),
    "cam_baseline": ("rta", PLANNER_OFF),
    "cam_gamead_norta": ("rta_off", ()),
    "obj_gamead": (None, ()),
    "obj_baseline": (None, PLANNER_OFF),
}
"""planner -> (the stage-1 variant it starts from, None for object mode; its ExperimentConfig.replace changes).
Camera GameAD and the camera baseline start from the same stage-1 model (the paper's RTA), so that the planner
modules are their only difference; `cam_gamead_norta` is GameAD's planner on the RTA-off perception (RTA's share,
the planner fixed); the object twins train the same planners on object input."""


RESCORING: dict[str, str] = {
    "on": "rescore on",
    "off": "rescore off",
    "val": "rescore at val F1",
}
"""The closed loop's rescoring settings and their names in reports: the checkpoint's own confidence threshold
(SparseDrive's 0.5), none, and the threshold chosen on the validation scenes (gamead/study/rescore_calibration.py)."""


def stage1_of(planner: str) -> str | None:
    return PLANNERS[planner][0]


@dataclasses.dataclass(frozen=True)
class CameraStudyConfig:
    """What the camera study runs.

    Attributes:
        data: the record store, recorded with cameras.
        out: run directory (models, curves, test metrics, timings).
        results: where camera_study.md, camera_study.json and camera_study_curves.png go.
        preset: camera preset every variant trains (its stage-1 form).
        steps, chunk, batch_size: training steps, steps between validation passes, batch size.
        train_per_family, val_per_family: the scene split by index within each family (the rest is the test split).
        variants: CAMERA_VARIANTS to run; RTA off must be among them (everything is compared with it).
        seeds: training seeds (every variant trains at each; pairs are by seed).
        max_range: metres around the ego within which detection AP counts boxes.
        eval_batch_size: batch size of the validation and test passes.
        workers: processes running tasks at once.
        plan_steps: stage-2 steps of the camera planners and training steps of their object twins
            (gamead/study/camera_planning.py); 0 runs no planning at all.
        families, episodes, episode_seed, ego: the closed loop of every planner: the families, episodes per planner,
            family and training seed, the first episode seed (test seeds, as `gamead study`'s), the ego model; 0
            episodes drives none.
        rescoring: the RESCORING settings every planner drives, on the same episode seeds: collision-aware rescoring
            "on" (the checkpoint's threshold), "off", "val" (the threshold chosen on the validation scenes).
        episode_keyframes: closed-loop episode length (None: the world's, 40 keyframes = 20 s).
    """

    data: str
    out: str = "runs/camera_study"
    results: str = "results"
    preset: str = "tiny-camera"
    steps: int = 2000
    chunk: int = 250
    batch_size: int = 2
    train_per_family: int = 50
    val_per_family: int = 2
    variants: tuple[str, ...] = tuple(CAMERA_VARIANTS)
    seeds: tuple[int, ...] = (0, 1)
    max_range: float = 30.0
    eval_batch_size: int = 4
    workers: int = 2
    plan_steps: int = 0
    families: tuple[str, ...] = ("city", "intersection")
    episodes: int = 100
    episode_seed: int = 40_000
    ego: str = "pid"
    episode_keyframes: int | None = None
    rescoring: tuple[str, ...] = ("on", "off")

    def __post_init__(self) -> None:
        require_integers(self, "camera_study", ("steps", "chunk", "batch_size", "train_per_family", "val_per_family",
                                                "eval_batch_size", "workers"), minimum=1)  # fmt: skip
        unknown = [v for v in self.variants if v not in CAMERA_VARIANTS]
        if unknown:
            raise ValueError(f"--variants: unknown {unknown}; expected some of {list(CAMERA_VARIANTS)}")
        if REFERENCE not in self.variants:
            raise ValueError(f"--variants: the camera study compares against {REFERENCE!r}; include it")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"--seeds: expected distinct training seeds, got {list(self.seeds)}")
        if not (math.isfinite(self.max_range) and self.max_range > 0):
            raise ValueError(f"--max-range: expected metres > 0, got {self.max_range}")
        require_integers(self, "camera_study", ("plan_steps", "episodes", "episode_seed"), minimum=0)
        if self.plan_steps:
            needed = {stage1_of(p) for p in PLANNERS}
            missing = sorted(v for v in needed if v is not None and v not in self.variants)
            if missing:
                raise ValueError(f"--plan-steps: the camera planners start from the stage-1 variants {missing}; "
                                 "add them to --variants")  # fmt: skip
            from gamead.sim.controller import EGO_MODELS
            from gamead.world.families import FAMILIES

            unknown_families = [f for f in self.families if f not in FAMILIES]
            if not self.families or unknown_families or len(set(self.families)) != len(self.families):
                raise ValueError(f"--families: expected distinct names among {list(FAMILIES)}, got "
                                 f"{list(self.families)}")  # fmt: skip
            unknown_settings = [r for r in self.rescoring if r not in RESCORING]
            if not self.rescoring or unknown_settings or len(set(self.rescoring)) != len(self.rescoring):
                raise ValueError(f"--rescoring: expected distinct settings among {list(RESCORING)}, got "
                                 f"{list(self.rescoring)}")  # fmt: skip
            if self.ego not in EGO_MODELS:
                raise ValueError(f"--ego: expected one of {list(EGO_MODELS)}, got {self.ego!r}")
        if self.episode_keyframes is not None and self.episode_keyframes < 1:
            raise ValueError(f"--episode-keyframes: expected >= 1, got {self.episode_keyframes}")

    @property
    def root(self) -> Path:
        return Path(self.out)


@dataclasses.dataclass(frozen=True)
class CameraTask:
    """`train` (stage 1 in chunks, a validation pass after each) or `test` (the final model on the test scenes) of a
    stage-1 variant; `plan_train`, `plan_test` or `drive` (stage 2 or object training, open loop, closed loop) of a
    planner (PLANNERS)."""

    kind: str
    variant: str
    seed: int

    @property
    def name(self) -> str:
        return f"{self.kind} {self.variant}-seed{self.seed}"

    @property
    def needs(self) -> str | None:
        if self.kind == "train":
            return None
        if self.kind == "test":
            return CameraTask("train", self.variant, self.seed).name
        if self.kind == "plan_train":
            stage1 = stage1_of(self.variant)
            return None if stage1 is None else CameraTask("train", stage1, self.seed).name
        return CameraTask("plan_train", self.variant, self.seed).name


def camera_run_dir(cfg: CameraStudyConfig, name: str, seed: int) -> Path:
    """OUT/models/<name>-seed<seed>: the run of a stage-1 variant or a planner."""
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
