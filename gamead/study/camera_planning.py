"""Planning in the camera study: stage 2 of camera GameAD and of its camera baseline,
their object-mode twins trained on the same scenes, open loop on the test scenes, and paired closed loop on one family.

- `cam_gamead`: stage 2 from the stage-1 model with the paper's RTA at the same training seed, every planner module
  on (the preset's).
- `cam_baseline`: stage 2 from the RTA-off stage-1 model, SPA, MRSA and RCES off: SparseDrive in camera mode.
- `obj_gamead`, `obj_baseline`: the same planners (the preset's planner and training settings, same steps, batch and
  seed) in object mode, on the same training scenes: the reference of the L2 goal (camera within 1.5x of object).

Stage 2 starts from the stage-1 checkpoint (`gamead train --stage 2 --init`), so a camera planner's task waits for its
stage-1 training; the object twins wait for nothing. Every task is resumable: a finished training, evaluation or
episode is never redone (episodes are keyed on their run, see gamead.sim.closed_loop).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from gamead.study.camera_base import (
    CAMERA_VARIANTS,
    PLANNERS,
    CameraStudyConfig,
    CameraTask,
    camera_run_dir,
    cell,
    finite_mean,
    read_json,
    stage1_of,
    store_resolution,
)

PAIRS = (("cam_gamead", "cam_baseline"), ("obj_gamead", "obj_baseline"), ("cam_gamead", "obj_gamead"),
         ("cam_baseline", "obj_baseline"))  # fmt: skip
"""The paired closed-loop comparisons (first minus second, same training seed and episode seeds)."""
TWIN = {"cam_gamead": "obj_gamead", "cam_baseline": "obj_baseline"}
PLAN_METRICS = "plan_metrics.json"
INIT_JSON = "init.json"
"""RUN/init.json of a camera planner: the stage-1 checkpoint its stage 2 started from and that file's sha256."""
KEYFRAME_SECONDS = 0.5
"""Simulated seconds between two keyframes (the world plans at 2 Hz)."""


def planner_config(cfg: CameraStudyConfig, planner: str, seed: int):
    """The ExperimentConfig of a planner (CameraStudyConfig `cfg`) at a training seed."""
    from gamead.config import get_config
    from gamead.perception.sparse_perception import with_stage

    stage1, changes = PLANNERS[planner]
    base = get_config(cfg.preset)
    if stage1 is None:
        base = base.replace(mode="object")
    else:
        base = with_stage(base, 2).replace(**dict(CAMERA_VARIANTS[stage1]))
        size = store_resolution(cfg.data)
        if size is not None:  # trained, and so driven, at the store's image size
            base = base.replace(camera__image_width=size[0], camera__image_height=size[1])
    base = base.replace(train__steps=cfg.plan_steps, train__batch_size=cfg.batch_size, train__seed=seed)
    return base.replace(**dict(changes))


def closed_loop_run(cfg: CameraStudyConfig, planner: str, seed: int):
    """The ClosedLoopConfig of a planner's episodes (under OUT/closed_loop/)."""
    from gamead.checkpoint import CHECKPOINT
    from gamead.sim.closed_loop import ClosedLoopConfig

    overrides = {} if cfg.episode_keyframes is None else {"episode_keyframes": cfg.episode_keyframes}
    return ClosedLoopConfig(planner=str(camera_run_dir(cfg, planner, seed) / CHECKPOINT), family=cfg.family,
                            out=str(cfg.root / "closed_loop"), episodes=cfg.episodes, seed=cfg.episode_seed,
                            ego=cfg.ego, world_overrides=overrides)  # fmt: skip


# --- tasks (run in worker processes) --------------------------------------------------------------------------------


def run_planning_task(cfg: CameraStudyConfig, task: CameraTask) -> bool:
    """Run (or find finished) a `plan_train`, `plan_test` or `drive` task; True when anything ran."""
    return {"plan_train": _train, "plan_test": _test, "drive": _drive}[task.kind](cfg, task)


def _step(ckpt: Path) -> int:
    from gamead.checkpoint import load_checkpoint

    return int(load_checkpoint(ckpt, ("step",))["step"])


def started_from(run: Path, init: Path | None) -> tuple[dict[str, str] | None, bool]:
    """(what RUN/init.json should say for the stage-1 checkpoint `init`, whether the run in RUN started from another
    one): a stage 2 whose stage-1 model has since changed (trained further, retrained) must start again, never be
    resumed or reused under the same name. Object twins (init None) have no stage 1."""
    from gamead.io import file_sha256

    if init is None:
        return None, False
    want = {"init": str(init), "sha256": file_sha256(init)}
    had = read_json(run / INIT_JSON)
    return want, had is not None and had.get("sha256") != want["sha256"]


def _train(cfg: CameraStudyConfig, task: CameraTask) -> bool:
    from gamead.checkpoint import CHECKPOINT
    from gamead.io import write_json
    from gamead.study.plan import split_scenes, training_view
    from gamead.train import train

    run = camera_run_dir(cfg, task.variant, task.seed)
    stage1 = stage1_of(task.variant)
    init = None if stage1 is None else camera_run_dir(cfg, stage1, task.seed) / CHECKPOINT
    record, stale = started_from(run, init)
    if not stale and (run / CHECKPOINT).is_file() and _step(run / CHECKPOINT) >= cfg.plan_steps:
        return False
    if record is not None:
        write_json(record, run / INIT_JSON)
    view = training_view(cfg.data, split_scenes(cfg.data, cfg.train_per_family, cfg.val_per_family)["train"],
                         cfg.root / "train_store")  # fmt: skip
    train(planner_config(cfg, task.variant, task.seed), view, run, resume=not stale, overwrite=stale,
          steps=cfg.plan_steps, progress=False, init=init)  # fmt: skip
    return True


def _test(cfg: CameraStudyConfig, task: CameraTask) -> bool:
    """Open-loop planning (and, for camera models, perception) metrics on the test scenes, rescoring on; reused while
    the checkpoint (its sha256) and the scene list are the same."""
    from gamead.checkpoint import CHECKPOINT
    from gamead.evaluate import evaluate
    from gamead.io import file_sha256, write_json
    from gamead.study.plan import split_scenes

    scenes = split_scenes(cfg.data, cfg.train_per_family, cfg.val_per_family)["test"]
    run = camera_run_dir(cfg, task.variant, task.seed)
    path = run / PLAN_METRICS
    cached = read_json(path) or {}
    sha256 = file_sha256(run / CHECKPOINT)
    if cached.get("sha256") == sha256 and cached.get("scenes") == scenes:
        return False
    metrics = evaluate(run / CHECKPOINT, cfg.data, run / "test_eval", scenes=scenes, batch_size=cfg.eval_batch_size,
                       progress=False)  # fmt: skip
    write_json({**metrics, "scenes": scenes, "sha256": sha256}, path)
    return True


def _drive(cfg: CameraStudyConfig, task: CameraTask) -> bool:
    from gamead.sim.closed_loop import episode_history, pending_seeds, run_closed_loop

    run = closed_loop_run(cfg, task.variant, task.seed)
    todo = pending_seeds(run, episode_history(run))
    run_closed_loop(run, progress=False, restart=True)
    return bool(todo)


# --- the report -----------------------------------------------------------------------------------------------------


def gather_planning(cfg: Any) -> dict[str, Any] | None:
    """The planning part of the report, from what is on disk (None when the study has no stage 2)."""
    from gamead.metrics.paired import paired_difference, paired_score
    from gamead.sim.closed_loop import finished_episodes

    if not cfg.plan_steps:
        return None
    episodes = {(p, s): finished_episodes(closed_loop_run(cfg, p, s)) if cfg.episodes else {}
                for p in PLANNERS for s in cfg.seeds}  # fmt: skip
    rows: dict[str, Any] = {}
    for planner in PLANNERS:
        tests = {s: read_json(camera_run_dir(cfg, planner, s) / PLAN_METRICS) for s in cfg.seeds}
        tests = {s: t for s, t in tests.items() if t}
        drives = [r for s in cfg.seeds for r in episodes[(planner, s)].values()]
        ok = [r for r in drives if r.get("status") == "ok"]
        seconds, simulated = sum(r.get("seconds", 0.0) for r in ok), sum(r.get("sim_seconds", 0.0) for r in ok)
        rows[planner] = {
            "seeds": sorted(tests),
            "L2_avg": finite_mean([tests[s]["L2_avg"] for s in sorted(tests)]),
            "col_avg": finite_mean([tests[s]["col_avg"] for s in sorted(tests)]),
            "L2_per_seed": [tests[s]["L2_avg"] for s in sorted(tests)],
            "episodes": len(drives),
            **{key: finite_mean([paired_score(r, key) for r in drives]) for key in ("collision", "driving_score",
                                                                                "route_completion")},
            **{key: finite_mean([r.get(key) for r in ok]) for key in ("rescore_flags", "mode_flips")},
            "ms_per_keyframe": 1000.0 * seconds * KEYFRAME_SECONDS / simulated if simulated > 0 else None,
        }  # fmt: skip
    for planner, twin in TWIN.items():
        mine, theirs = rows[planner]["L2_avg"], rows[twin]["L2_avg"]
        rows[planner]["L2_over_object"] = mine / theirs if mine is not None and theirs else None
    pairs = {f"{a} − {b}": paired_difference({s: (episodes[(b, s)], episodes[(a, s)]) for s in cfg.seeds})
             for a, b in PAIRS}  # fmt: skip
    return {"plan_steps": cfg.plan_steps, "family": cfg.family, "episode_seed": cfg.episode_seed,
            "ego": cfg.ego, "rows": rows, "pairs": pairs}  # fmt: skip


def planning_markdown(data: Mapping[str, Any]) -> list[str]:
    """The report's planning sections."""
    lines = [
        f"## Planning: stage 2 ({data['plan_steps']} steps) and its object-mode twins, test scenes, open loop", "",
        "Stage 2 of camera GameAD starts from the RTA (paper's) stage-1 model, the camera baseline from RTA off; the "
        "object twins train the same planners on object input, same scenes, steps, batch and seeds. Cumulative L2 "
        "and collision rate, rescoring on; the goal is camera L2 within 1.5x of its object twin.", "",
        "| planner | seeds | L2 avg m [per seed] | col avg % | L2 / object twin |", "|---|---|---|---|---|",
    ]  # fmt: skip
    for name, row in data["rows"].items():
        per_seed = ", ".join(cell(v) for v in row["L2_per_seed"])
        lines.append(f"| {name} | {len(row['seeds'])} | {cell(row['L2_avg'])} [{per_seed}] | "
                     f"{cell(row['col_avg'])} | {cell(row.get('L2_over_object'), 2)} |")  # fmt: skip
    lines += [
        "", f"## Closed loop from images: {data['family']}, episode seeds from {data['episode_seed']}, "
        f"{data['ego']} ego, rescoring on", "",
        "Wall time per keyframe: world step, camera rendering (camera models) and the model, one thread, per 0.5 s "
        "of simulated time. A failed episode counts 0 in DS and RC. Rescore flag %: keyframes at which rescoring "
        "penalised a mode (docs/metrics.md); mode flip %: chosen-mode changes under one command.", "",
        "| planner | episodes | col % | DS | RC % | rescore flag % | mode flip % | ms per keyframe |",
        "|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for name, row in data["rows"].items():
        col = None if row["collision"] is None else 100.0 * row["collision"]
        lines.append(f"| {name} | {row['episodes']} | {cell(col, 1)} | {cell(row['driving_score'], 1)} | "
                     f"{cell(row['route_completion'], 1)} | {cell(row.get('rescore_flags'), 1)} | "
                     f"{cell(row.get('mode_flips'), 1)} | {cell(row['ms_per_keyframe'], 0)} |")  # fmt: skip
    lines += ["", "Paired (same training seed and episode seeds), bootstrap 95 % CI over training seeds and episodes; "
              "McNemar b = only the first collides, c = only the second:", "",
              "| comparison | pairs | Δcol % [95 % CI] | ΔDS [95 % CI] | ΔRC % [95 % CI] | McNemar b / c, p |",
              "|---|---|---|---|---|---|"]  # fmt: skip
    for name, pair in data["pairs"].items():
        cells = [f"{cell(s['mean'], 1, True)} [{cell(s['ci_low'], 1, True)}, {cell(s['ci_high'], 1, True)}]"
                 for s in pair["scores"].values()]  # fmt: skip
        mc = pair["mcnemar"]
        lines.append(f"| {name} | {pair['pairs']} | " + " | ".join(cells) +
                     f" | {mc['only_b']} / {mc['only_a']}, {mc['p']:.3g} |")  # fmt: skip
    return [*lines, ""]
