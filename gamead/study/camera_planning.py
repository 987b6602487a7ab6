"""Planning in the camera study: stage 2 of camera GameAD and of its camera baseline on the same perception, GameAD's
planner on the perception without RTA, their object-mode twins trained on the same scenes, open loop on the test
scenes, and paired closed loop in each of `families`, rescoring on, off and at the threshold chosen on validation
(gamead/study/rescore_calibration.py) (RESULTS/camera_drive.md and .json).

- `cam_gamead`: stage 2 from the stage-1 model with the paper's RTA at the same training seed, every planner module
  on (the preset's).
- `cam_baseline`: stage 2 from the same stage-1 model, SPA, MRSA and RCES off: the planner modules are the only
  difference to `cam_gamead`.
- `cam_gamead_norta`: GameAD's planner, stage 2 from the RTA-off stage-1 model: RTA's share with the planner fixed.
- `obj_gamead`, `obj_baseline`: the same planners (the preset's planner and training settings, same steps, batch and
  seed) in object mode, on the same training scenes: the reference of the L2 goal (camera within 1.5x of object).

Stage 2 starts from the stage-1 checkpoint (`gamead train --stage 2 --init`), so a camera planner's task waits for its
stage-1 training; the object twins wait for nothing. Every task is resumable: a finished training, evaluation or
episode is never redone (episodes are keyed on their run, see gamead.sim.closed_loop).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from gamead.study.camera_base import (
    CAMERA_VARIANTS,
    PLANNERS,
    RESCORING,
    CameraStudyConfig,
    CameraTask,
    camera_run_dir,
    cell,
    finite_mean,
    read_json,
    stage1_of,
    store_resolution,
)

PAIRS: tuple[tuple[str, str, str], ...] = (
    ("camera GameAD − object GameAD", "cam_gamead", "obj_gamead"),
    ("camera GameAD − camera baseline", "cam_gamead", "cam_baseline"),
    ("camera RTA − camera no RTA", "cam_gamead", "cam_gamead_norta"),
    ("object GameAD − object baseline", "obj_gamead", "obj_baseline"),
    ("camera baseline − object baseline", "cam_baseline", "obj_baseline"),
)
"""The paired closed-loop comparisons: (name, first, second), first minus second on the same training seed, family,
episode seed and rescoring."""
ALL_FAMILIES = "all"
"""The `family` of a comparison pooled over the study's families."""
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


def closed_loop_run(cfg: CameraStudyConfig, planner: str, seed: int, family: str, setting: str = "on"):
    """The ClosedLoopConfig of a planner's episodes in one family and rescoring setting (under OUT/closed_loop/);
    None for "val" while the planner is not calibrated."""
    from gamead.checkpoint import CHECKPOINT
    from gamead.sim.closed_loop import ClosedLoopConfig
    from gamead.study.rescore_calibration import setting_threshold

    try:
        rescore, threshold = setting_threshold(cfg, planner, seed, setting)
    except LookupError:
        return None
    overrides = {} if cfg.episode_keyframes is None else {"episode_keyframes": cfg.episode_keyframes}
    return ClosedLoopConfig(planner=str(camera_run_dir(cfg, planner, seed) / CHECKPOINT), family=family,
                            out=str(cfg.root / "closed_loop"), episodes=cfg.episodes, seed=cfg.episode_seed,
                            ego=cfg.ego, world_overrides=overrides, rescore=rescore,
                            rescore_confidence=threshold)  # fmt: skip


def drives(cfg: CameraStudyConfig) -> list[tuple[str, str]]:
    """The (family, rescoring) settings every planner drives, in order."""
    return [(f, r) for f in cfg.families for r in cfg.rescoring]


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
    from gamead.study.rescore_calibration import calibrate, read_calibration

    worked = False
    if "val" in cfg.rescoring and read_calibration(cfg, task.variant, task.seed) is None:
        calibrate(cfg, task.variant, task.seed)
        worked = True
    for family, setting in drives(cfg):
        run = closed_loop_run(cfg, task.variant, task.seed, family, setting)
        assert run is not None  # calibrated above
        worked |= bool(pending_seeds(run, episode_history(run)))
        run_closed_loop(run, progress=False, restart=True)
    return worked


# --- the report -----------------------------------------------------------------------------------------------------


def gather_planning(cfg: CameraStudyConfig) -> dict[str, Any] | None:
    """The planning part of the report, from what is on disk (None when the study has no stage 2): open loop per
    planner, closed loop per planner and rescoring setting (pooled over families and seeds), and the paired
    comparisons (`comparisons`)."""
    from gamead.sim.closed_loop import finished_episodes
    from gamead.study.rescore_calibration import calibration_rows

    if not cfg.plan_steps:
        return None
    runs = {(p, s, f, r): closed_loop_run(cfg, p, s, f, r) if cfg.episodes else None
            for p in PLANNERS for s in cfg.seeds for f, r in drives(cfg)}  # fmt: skip
    episodes = {key: {} if run is None else finished_episodes(run) for key, run in runs.items()}
    rows: dict[str, Any] = {}
    for planner in PLANNERS:
        tests = {s: read_json(camera_run_dir(cfg, planner, s) / PLAN_METRICS) for s in cfg.seeds}
        tests = {s: t for s, t in tests.items() if t}
        rows[planner] = {
            "seeds": sorted(tests),
            "L2_avg": finite_mean([tests[s]["L2_avg"] for s in sorted(tests)]),
            "col_avg": finite_mean([tests[s]["col_avg"] for s in sorted(tests)]),
            "L2_per_seed": [tests[s]["L2_avg"] for s in sorted(tests)],
            "drive": {_setting(r): _drive_row([e for (p, _, _, r2), got in episodes.items() if p == planner
                                                 and r2 == r for e in got.values()]) for r in cfg.rescoring},
        }  # fmt: skip
    for planner, twin in TWIN.items():
        mine, theirs = rows[planner]["L2_avg"], rows[twin]["L2_avg"]
        rows[planner]["L2_over_object"] = mine / theirs if mine is not None and theirs else None
    return {"plan_steps": cfg.plan_steps, "families": list(cfg.families), "episode_seed": cfg.episode_seed,
            "episodes": cfg.episodes, "ego": cfg.ego, "seeds": list(cfg.seeds), "rows": rows,
            "calibration": calibration_rows(cfg, list(PLANNERS)) if "val" in cfg.rescoring else [],
            "comparisons": comparisons(cfg, episodes)}  # fmt: skip


def _setting(setting: str) -> str:
    return RESCORING[setting]


def _drive_row(records: list[Mapping[str, Any]]) -> dict[str, Any]:
    """One planner's closed loop in one rescoring setting: episodes, mean scores, its decision traces, wall time."""
    from gamead.metrics.paired import paired_score

    ok = [r for r in records if r.get("status") == "ok"]
    seconds, simulated = sum(r.get("seconds", 0.0) for r in ok), sum(r.get("sim_seconds", 0.0) for r in ok)
    return {"episodes": len(records),
            **{k: finite_mean([paired_score(r, k) for r in records]) for k in ("collision", "driving_score",
                                                                                "route_completion")},
            **{k: finite_mean([r.get(k) for r in ok]) for k in ("rescore_flags", "mode_flips")},
            "ms_per_keyframe": 1000.0 * seconds * KEYFRAME_SECONDS / simulated if simulated > 0 else None}  # fmt: skip


def comparisons(cfg: CameraStudyConfig, episodes: Mapping[tuple, Mapping[int, Any]]) -> list[dict[str, Any]]:
    """Every PAIRS comparison per rescoring setting, in each family and pooled over them (family ALL_FAMILIES):
    {"name", "family", "rescore", "pairs", "delta_col", "ci", "delta_ds", "delta_rc", "mcnemar": [b, c, p]} with
    the paired bootstrap 95 % CI of Δcol (over training seeds and episodes), b = episodes where only the first
    collides, c = only the second (gamead.metrics.paired)."""
    from gamead.metrics.paired import paired_difference

    def pooled(planner: str, seed: int, families: Sequence[str], rescore: str) -> dict[tuple[str, int], Any]:
        return {(f, e): r for f in families for e, r in episodes[(planner, seed, f, rescore)].items()}

    out = []
    for name, first, second in PAIRS:
        for rescore in cfg.rescoring:
            for family in [*cfg.families, ALL_FAMILIES] if len(cfg.families) > 1 else list(cfg.families):
                wanted = cfg.families if family == ALL_FAMILIES else (family,)
                diff = paired_difference({s: (pooled(second, s, wanted, rescore), pooled(first, s, wanted, rescore))
                                          for s in cfg.seeds})  # fmt: skip
                col, ds, rc = (diff["scores"][k] for k in ("collision", "driving_score", "route_completion"))
                mc = diff["mcnemar"]
                out.append({"name": name, "family": family, "rescore": rescore, "pairs": diff["pairs"],
                            "delta_col": col["mean"], "ci": [col["ci_low"], col["ci_high"]],
                            "delta_ds": ds["mean"], "delta_rc": rc["mean"],
                            "mcnemar": [mc["only_b"], mc["only_a"], mc["p"]]})  # fmt: skip
    return out


def planning_markdown(data: Mapping[str, Any]) -> list[str]:
    """The report's planning sections."""
    lines = [
        f"## Planning: stage 2 ({data['plan_steps']} steps) and its object-mode twins, test scenes, open loop", "",
        "Stage 2 of camera GameAD and of the camera baseline start from the same stage-1 model (the paper's RTA); "
        "cam_gamead_norta is GameAD's planner from the RTA-off model; the object twins train the same planners on "
        "object input, same scenes, steps, batch and seeds. Cumulative L2 and collision rate, rescoring on; the goal "
        "is camera L2 within 1.5x of its object twin.", "",
        "| planner | seeds | L2 avg m [per seed] | col avg % | L2 / object twin |", "|---|---|---|---|---|",
    ]  # fmt: skip
    for name, row in data["rows"].items():
        per_seed = ", ".join(cell(v) for v in row["L2_per_seed"])
        lines.append(f"| {name} | {len(row['seeds'])} | {cell(row['L2_avg'])} [{per_seed}] | "
                     f"{cell(row['col_avg'])} | {cell(row.get('L2_over_object'), 2)} |")  # fmt: skip
    return [*lines, "", *drive_markdown(data)]


def drive_markdown(data: Mapping[str, Any]) -> list[str]:
    """The closed-loop sections: per planner and rescoring setting, the validation-chosen thresholds, then the paired
    comparisons."""
    from gamead.study.rescore_calibration import calibration_markdown

    lines = [
        f"## Closed loop from images: {', '.join(data['families'])}, {data['episodes']} episodes per family and "
        f"training seed from seed {data['episode_seed']}, {data['ego']} ego", "",
        "Pooled over families and training seeds. A failed episode counts 0 in DS and RC. Rescore flag %: keyframes "
        "at which rescoring penalised a mode (docs/metrics.md); mode flip %: chosen-mode changes under one command. "
        "Wall time per keyframe: world step, camera rendering (camera models) and the model, one thread, per 0.5 s "
        "of simulated time.", "",
        "| planner | rescoring | episodes | col % | DS | RC % | rescore flag % | mode flip % | ms per keyframe |",
        "|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for name, row in data["rows"].items():
        for setting, d in row["drive"].items():
            col = None if d["collision"] is None else 100.0 * d["collision"]
            lines.append(f"| {name} | {setting} | {d['episodes']} | {cell(col, 1)} | {cell(d['driving_score'], 1)} | "
                         f"{cell(d['route_completion'], 1)} | {cell(d['rescore_flags'], 1)} | "
                         f"{cell(d['mode_flips'], 1)} | {cell(d['ms_per_keyframe'], 0)} |")  # fmt: skip
    calibration = calibration_markdown(data.get("calibration", []))
    lines += ["", *calibration, "Paired (same training seed, family, episode seed and rescoring), bootstrap 95 % CI "
              "over training seeds and episodes; McNemar b = only the first collides, c = only the second:", "",
              "| comparison | family | rescoring | pairs | Δcol % [95 % CI] | ΔDS | ΔRC % | McNemar b / c, p |",
              "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for c in data["comparisons"]:
        b, c2, pv = c["mcnemar"]
        ci = f"[{cell(c['ci'][0], 1, True)}, {cell(c['ci'][1], 1, True)}]"
        lines.append(f"| {c['name']} | {c['family']} | {_setting(c['rescore'])} | {c['pairs']} | "
                     f"{cell(c['delta_col'], 1, True)} {ci} | {cell(c['delta_ds'], 1, True)} | "
                     f"{cell(c['delta_rc'], 1, True)} | {b} / {c2}, {pv:.3g} |")  # fmt: skip
    return [*lines, ""]
