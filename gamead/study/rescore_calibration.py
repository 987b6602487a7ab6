"""The camera study's third rescoring setting, "val": each planner rescores from the confidence that its own agents
reach on the validation scenes (the best-F1 threshold, gamead.metrics.operating_point), not from SparseDrive's 0.5.

A from-scratch camera detector ranks cars but scores them 0.1-0.4 (docs/camera.md), so at 0.5 its planner's
collision-aware rescoring sees no agent and "rescore on" drives like "rescore off". The threshold is chosen on the
validation split only, from the planner's agent tokens (what rescoring reads: the confidence and centre of each
agent the planner gets) against the visible GT boxes within the study's `max_range`, matched within `RADIUS` metres.
RUN/rescore_calibration.json keeps it, keyed on the checkpoint's sha256, the scenes, the range and the radius.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from gamead.study.camera_base import RESCORING, CameraStudyConfig, camera_run_dir, cell, read_json

CALIBRATION_JSON = "rescore_calibration.json"
RADIUS = 2.0
"""Metres within which an agent token matches a GT box (the devkit's 2 m threshold)."""


def calibration_key(cfg: CameraStudyConfig, planner: str, seed: int) -> dict[str, Any]:
    """What a planner's calibration depends on: its checkpoint's bytes, the validation scenes, range and radius."""
    from gamead.checkpoint import CHECKPOINT
    from gamead.io import file_sha256
    from gamead.study.plan import split_scenes

    return {"sha256": file_sha256(camera_run_dir(cfg, planner, seed) / CHECKPOINT),
            "scenes": split_scenes(cfg.data, cfg.train_per_family, cfg.val_per_family)["val"],
            "max_range": cfg.max_range, "radius": RADIUS}  # fmt: skip


def read_calibration(cfg: CameraStudyConfig, planner: str, seed: int) -> dict[str, Any] | None:
    """The planner's calibration when it was made for its checkpoint as it is now (else None)."""
    from gamead.checkpoint import CHECKPOINT

    run = camera_run_dir(cfg, planner, seed)
    found = read_json(run / CALIBRATION_JSON)
    if found is None or not (run / CHECKPOINT).is_file():
        return None
    key = calibration_key(cfg, planner, seed)
    return found if all(found.get(k) == v for k, v in key.items()) else None


def agent_frames(model: Any, data: str, scenes: list[str], max_range: float, batch_size: int = 4) -> list[tuple]:
    """(agent confidence (n,), agent xy (n, 2), visible GT xy (m, 2)) per frame of `scenes`, the memory carried as
    `gamead eval` carries it; agents and GT within `max_range` metres of the ego."""
    import torch

    from gamead.evaluate import run_model
    from gamead.types import BoxIndex

    frames: list[tuple] = []

    def collect(batch: Any, out: Any, keep: list[int]) -> None:
        tokens = out.tokens
        for i in keep:
            mask = tokens.agent_mask[i]
            xy = tokens.agent_pos[i][mask].double().numpy()
            conf = tokens.agent_confidence[i][mask].double().numpy()
            seen = batch.agent_mask[i] & (batch.agent_num_points[i] >= 1)
            gt = batch.agent_boxes[i][seen][:, [BoxIndex.X, BoxIndex.Y]].double().numpy()
            near, gt_near = np.linalg.norm(xy, axis=-1) <= max_range, np.linalg.norm(gt, axis=-1) <= max_range
            frames.append((conf[near], xy[near], gt[gt_near]))

    with torch.no_grad():
        run_model(model, data, scenes, batch_size, "cpu", False, collect)
    return frames


def calibrate(cfg: CameraStudyConfig, planner: str, seed: int) -> dict[str, Any]:
    """Choose (or find made) the planner's rescoring threshold on the validation scenes; RUN/rescore_calibration.json
    says the threshold (None when no agent matched a GT: the planner then keeps its own), its precision, recall and
    F1 there, and the checkpoint's own threshold."""
    import time

    from gamead.checkpoint import CHECKPOINT, model_from_checkpoint
    from gamead.io import write_json
    from gamead.metrics.operating_point import best_f1_threshold

    found = read_calibration(cfg, planner, seed)
    if found is not None:
        return found
    key = calibration_key(cfg, planner, seed)
    start = time.perf_counter()
    model, model_cfg, _ = model_from_checkpoint(camera_run_dir(cfg, planner, seed) / CHECKPOINT)
    frames = agent_frames(model, cfg.data, key["scenes"], cfg.max_range, cfg.eval_batch_size)
    point = best_f1_threshold(frames, RADIUS)
    record = {**key, "frames": len(frames), "own_threshold": model_cfg.planner.rescore_confidence,
              **(dataclasses.asdict(point) if point is not None else {"threshold": None}),
              "seconds": time.perf_counter() - start}  # fmt: skip
    write_json(record, camera_run_dir(cfg, planner, seed) / CALIBRATION_JSON)
    return record


def setting_threshold(cfg: CameraStudyConfig, planner: str, seed: int, setting: str) -> tuple[bool, float | None]:
    """(rescoring on, the threshold to drive with, None for the checkpoint's own) of a rescoring setting; raises
    LookupError for "val" before the planner is calibrated."""
    if setting not in RESCORING:
        raise ValueError(f"--rescoring: expected some of {list(RESCORING)}, got {setting!r}")
    if setting != "val":
        return setting == "on", None
    found = read_calibration(cfg, planner, seed)
    if found is None:
        raise LookupError(f"{camera_run_dir(cfg, planner, seed)}: not calibrated yet")
    return True, found["threshold"]


def calibration_rows(cfg: CameraStudyConfig, planners: list[str]) -> list[dict[str, Any]]:
    """Every calibration made so far, for the report."""
    rows = []
    for planner in planners:
        for seed in cfg.seeds:
            found = read_calibration(cfg, planner, seed)
            if found is not None:
                rows.append({"planner": planner, "seed": seed,
                             **{k: found.get(k) for k in ("threshold", "precision", "recall", "f1", "agents",
                                                          "targets", "frames", "own_threshold")}})  # fmt: skip
    return rows


def calibration_markdown(rows: list[dict[str, Any]]) -> list[str]:
    """The report's table of the validation-chosen thresholds."""
    if not rows:
        return []
    lines = ["Rescoring \"val\": each planner's threshold, chosen on the validation scenes as the best F1 of its agent "
             f"tokens against the visible GT within range (matched within {RADIUS:g} m; "
             "gamead/study/rescore_calibration.py):", "",
             "| planner | seed | threshold | precision | recall | F1 | agents | GT | own threshold |",
             "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        lines.append(f"| {r['planner']} | {r['seed']} | {cell(r['threshold'])} | {cell(r['precision'])} | "
                     f"{cell(r['recall'])} | {cell(r['f1'])} | {r['agents'] or '—'} | {r['targets'] or '—'} | "
                     f"{cell(r['own_threshold'])} |")  # fmt: skip
    return [*lines, ""]
