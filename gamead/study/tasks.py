"""The study's tasks, each run (or found finished) in a worker process: train, open loop, closed loop."""

from __future__ import annotations

import json
import time
from typing import Any

from gamead.io import write_json
from gamead.study.plan import (
    VAL_LOSSES,
    StudyConfig,
    Task,
    closed_loop_config,
    open_loop_dir,
    run_dir,
    split_scenes,
    training_view,
    variant_config,
)


def run_task(cfg: StudyConfig, task: Task) -> dict[str, Any]:
    """Run (or find finished) one task; returns {"task", "seconds", "worked"}. Runs in a worker process."""
    import torch

    torch.set_num_threads(1)
    start = time.perf_counter()
    worked = {"train": _train, "open_loop": _open_loop, "closed_loop": _closed_loop}[task.kind](cfg, task)
    return {"task": task.name, "seconds": time.perf_counter() - start, "worked": worked}


def _train(cfg: StudyConfig, task: Task) -> bool:
    """Train to cfg.steps in chunks, the held-out loss after each; True when any step or evaluation ran."""
    from gamead.checkpoint import CHECKPOINT, model_from_checkpoint
    from gamead.evaluate import heldout_loss
    from gamead.train import train

    splits = split_scenes(cfg.data, cfg.train_per_family, cfg.val_per_family)
    view = training_view(cfg.data, splits["train"], cfg.root / "train_store")
    exp = variant_config(cfg.preset, task.variant, task.seed, cfg.steps, cfg.batch_size)
    run = run_dir(cfg, task.variant, task.seed)
    curve_path = run / VAL_LOSSES
    worked = False
    while True:
        curve = json.loads(curve_path.read_text()) if curve_path.is_file() else []
        if (run / CHECKPOINT).is_file():
            model, model_cfg, state = model_from_checkpoint(run / CHECKPOINT)
            step = int(state["step"])
            if step not in {row["step"] for row in curve}:
                terms = heldout_loss(model, model_cfg, cfg.data, splits["val"], cfg.batch_size)
                write_json(sorted([*curve, {"step": step, **terms}], key=lambda r: r["step"]), curve_path)
                worked = True
            if step >= cfg.steps:
                return worked
        else:
            step = 0
        chunk = cfg.chunk - step % cfg.chunk
        train(exp, view, run, resume=True, steps=cfg.steps, progress=False, stop_after=chunk)
        worked = True


def _open_loop(cfg: StudyConfig, task: Task) -> bool:
    """Open-loop results of one model on one split (rescoring on or off), cached on the checkpoint's bytes (its
    sha256: a model retrained in place is evaluated again), the step and the scene list."""
    from gamead.checkpoint import CHECKPOINT
    from gamead.evaluate import METRICS_JSON, evaluate
    from gamead.io import file_sha256

    scenes = split_scenes(cfg.data, cfg.train_per_family, cfg.val_per_family)[task.split]
    ckpt = run_dir(cfg, task.variant, task.seed) / CHECKPOINT
    out = open_loop_dir(cfg, task)
    cached = json.loads((out / METRICS_JSON).read_text()) if (out / METRICS_JSON).is_file() else {}
    digest = file_sha256(ckpt)
    fresh = cached.get("checkpoint_sha256") == digest and cached.get("study_scenes") == scenes
    if fresh and cached.get("step") == cfg.steps:
        return False
    metrics = evaluate(ckpt, cfg.data, out, scenes=scenes, progress=False, rescore=task.rescore)
    write_json({**metrics, "study_scenes": scenes, "checkpoint_sha256": digest}, out / METRICS_JSON)
    return True


def _closed_loop(cfg: StudyConfig, task: Task) -> bool:
    """Drive the task's unfinished episodes (a model retrained since moves its old episodes aside)."""
    from gamead.sim.closed_loop import episode_history, pending_seeds, run_closed_loop

    run = closed_loop_config(cfg, task)
    todo = pending_seeds(run, episode_history(run))
    run_closed_loop(run, progress=False, restart=True)
    return bool(todo)
