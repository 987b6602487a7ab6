"""`gamead camera-study`: camera-mode perception trained on the world's rendered cameras, with RTA off, on (the
paper's unidirectional map -> detection gate) and bidirectional, paired by training seed.

1. **Data.** A record store with cameras (`gamead record --family all --scenes N --cameras --resolution W H`; the
   model reads the images at the size they were rendered), split by scene index within each family as `gamead study`
   splits it: training scenes, validation scenes (the curves), test scenes (the table). The k-means anchors come from
   a view of the store holding only the training scenes.
2. **Training.** Stage 1 (perception only, the stage's backbone learning rate) of every variant at every training
   seed, in chunks of `chunk` steps; after each chunk one pass over the validation scenes gives the detection AP
   within `max_range` m (centre distance, gamead.metrics.center_ap), the map AP and every loss term, appended to
   RUN/val_curve.json.
3. **Test.** Each final model's detection and map AP on the test scenes (RUN/test_metrics.json, reused while the
   step and the scene list are the same).
4. **Planning** (with `plan_steps`; gamead/study/camera_planning.py). Stage 2 of camera GameAD and of its camera
   baseline from the same RTA model, GameAD's planner from RTA off, their object-mode twins on the same scenes, open
   loop on the test scenes and paired closed loop in each family, rescoring on, off and at the threshold chosen on
   validation, with the decision traces and the wall time per keyframe (RESULTS/camera_drive.md and
   camera_drive.json).
5. **Report.** RESULTS/camera_study.md, camera_study.json and camera_study_curves.png: per variant the test metrics
   per seed and their mean, the difference to RTA off at the same training seed, the train and validation curves,
   the planning tables, the training throughput and the wall time of every task, and every start's command and
   commit.

Every task is resumable (a finished chunk, evaluation or test is never redone) and runs in `workers` processes
(`gamead.study.runner.run_tasks`, one thread each).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gamead.io import atomic_open, write_json
from gamead.study.camera_base import (
    CAMERA_VARIANTS,
    PLANNERS,
    REFERENCE,
    CameraStudyConfig,
    CameraTask,
    camera_run_dir,
    cell,
    finite_mean,
    read_json,
    store_resolution,
)
from gamead.study.camera_planning import (
    drive_markdown,
    gather_planning,
    planner_config,
    planning_markdown,
    run_planning_task,
)
from gamead.study.plan import check_split, split_scenes, training_view
from gamead.study.report import chunk_means, code_commit
from gamead.study.runner import append_start, run_tasks
from gamead.workers import holds_lock

VAL_CURVE = "val_curve.json"
TEST_METRICS = "test_metrics.json"
HEADLINE = (("vehicle_AP", "vehicle AP"), ("AP_car", "car AP"), ("AP_pedestrian", "pedestrian AP"),
            ("mAP", "det mAP"))  # fmt: skip
"""Detection numbers in the table (keys of center_ap.evaluate_detection_ap); the map's mAP comes after them."""


def camera_plan(cfg: CameraStudyConfig) -> list[CameraTask]:
    """Seed by seed (a cut-short study has whole pairs), RTA off first; each model's test right after it; then, with
    plan_steps, each planner's training, open loop and closed loop."""
    order = [REFERENCE, *[v for v in cfg.variants if v != REFERENCE]]
    planning = ("plan_train", "plan_test", "drive") if cfg.episodes else ("plan_train", "plan_test")
    tasks = []
    for s in cfg.seeds:
        tasks += [CameraTask(kind, v, s) for v in order for kind in ("train", "test")]
        if cfg.plan_steps:
            tasks += [CameraTask(kind, p, s) for p in PLANNERS for kind in planning]
    return tasks


def camera_variant_config(cfg: CameraStudyConfig, variant: str, seed: int):
    """The stage-1 ExperimentConfig of a variant at a training seed."""
    from gamead.config import get_config
    from gamead.perception.sparse_perception import with_stage

    base = get_config(cfg.preset)
    if base.mode != "camera":
        raise ValueError(f"--preset {cfg.preset}: the camera study trains camera presets, got mode {base.mode!r}")
    base = with_stage(base, 1).replace(train__steps=cfg.steps, train__batch_size=cfg.batch_size, train__seed=seed)
    size = store_resolution(cfg.data)
    if size is not None:  # the size the model is trained, and so driven and exported, at (train.with_store_image_size)
        base = base.replace(camera__image_width=size[0], camera__image_height=size[1])
    return base.replace(**dict(CAMERA_VARIANTS[variant]))


def check_camera_models(cfg: CameraStudyConfig) -> None:
    """Refuse an --out whose models were trained with another config than this study's options make (another
    --preset, --steps, --batch-size, --data resolution, variant or stage-2 setting): their numbers would be reported
    under the new options. RunMismatch names the model and the fields that differ."""
    from gamead.config import ExperimentConfig, migrate_config
    from gamead.errors import RunMismatch
    from gamead.io import tree_differences

    expected = {camera_run_dir(cfg, v, s): camera_variant_config(cfg, v, s) for v in cfg.variants for s in cfg.seeds}
    if cfg.plan_steps:
        expected |= {camera_run_dir(cfg, p, s): planner_config(cfg, p, s) for p in PLANNERS for s in cfg.seeds}
    for run, config in expected.items():
        saved = read_json(run / "config.json")
        if saved is None:
            continue
        differs = tree_differences(ExperimentConfig.from_dict(migrate_config(saved)).to_dict(), config.to_dict())
        if differs:
            raise RunMismatch(f"--out {cfg.root}: {run.name} was trained with another config than these options make "
                              f"(differs in: {', '.join(differs[:6])}); its numbers would be reported under them. "
                              "Use another --out, or the options it was run with")  # fmt: skip


def check_camera_store(data: str) -> None:
    """The store must hold rendered cameras (dataset.json's `cameras`)."""
    meta_path = Path(data) / "dataset.json"
    meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
    if not meta.get("cameras"):
        raise ValueError(f"--data {data}: {meta_path} does not say the store has cameras; record it with "
                         "`gamead record ... --cameras --resolution W H`")  # fmt: skip


# --- tasks (run in worker processes) --------------------------------------------------------------------------------


def run_camera_task(cfg: CameraStudyConfig, task: CameraTask) -> dict[str, Any]:
    """Run (or find finished) one task; returns {"task", "seconds", "worked"} (and the steps a training ran)."""
    import torch

    torch.set_num_threads(1)
    start = time.perf_counter()
    if task.kind not in ("train", "test"):
        worked = run_planning_task(cfg, task)
        return {"task": task.name, "seconds": time.perf_counter() - start, "worked": worked}
    if task.kind == "train":
        worked, steps, train_seconds = _train(cfg, task)
        return {"task": task.name, "seconds": time.perf_counter() - start, "worked": worked, "steps": steps,
                "train_seconds": train_seconds}  # fmt: skip
    worked = _test(cfg, task)
    return {"task": task.name, "seconds": time.perf_counter() - start, "worked": worked}


def _load(ckpt: Path) -> tuple[Any, Any, int]:
    """(model, its config, its step) of a checkpoint, read once for both the resume decision and the evaluation."""
    from gamead.checkpoint import model_from_checkpoint

    model, model_cfg, state = model_from_checkpoint(ckpt)
    return model, model_cfg, int(state["step"])


def _evaluate(cfg: CameraStudyConfig, model: Any, model_cfg: Any, step: int, scenes: Sequence[str],
              losses: bool) -> dict[str, Any]:  # fmt: skip
    import torch

    from gamead.evaluate import evaluate_perception
    from gamead.model import place_model

    device = "cuda" if torch.cuda.is_available() else "cpu"  # as gamead eval and gamead train choose
    metrics = evaluate_perception(place_model(model, model_cfg, device), cfg.data, scenes, cfg.eval_batch_size,
                                  device=device, amp=model_cfg.train.amp, max_range=cfg.max_range,
                                  loss_cfg=model_cfg if losses else None)  # fmt: skip
    return {"step": step, **metrics}


def _train(cfg: CameraStudyConfig, task: CameraTask) -> tuple[bool, int, float]:
    """Train to cfg.steps in chunks with a validation pass after each; (whether anything ran, the steps trained, the
    seconds spent training them, validation passes not included)."""
    from gamead.checkpoint import CHECKPOINT
    from gamead.train import train

    splits = split_scenes(cfg.data, cfg.train_per_family, cfg.val_per_family)
    view = training_view(cfg.data, splits["train"], cfg.root / "train_store")
    exp = camera_variant_config(cfg, task.variant, task.seed)
    run = camera_run_dir(cfg, task.variant, task.seed)
    curve_path = run / VAL_CURVE
    worked, trained, seconds = False, 0, 0.0
    while True:
        curve = json.loads(curve_path.read_text()) if curve_path.is_file() else []
        step = 0
        if (run / CHECKPOINT).is_file():
            model, model_cfg, step = _load(run / CHECKPOINT)
            if step not in {row["step"] for row in curve}:
                row = _evaluate(cfg, model, model_cfg, step, splits["val"], losses=True)
                write_json(sorted([*curve, row], key=lambda r: r["step"]), curve_path)
                worked = True
        if step >= cfg.steps:
            return worked, trained, seconds
        chunk = cfg.chunk - step % cfg.chunk
        began = time.perf_counter()
        train(exp, view, run, resume=True, steps=cfg.steps, progress=False, stop_after=chunk)
        worked, trained = True, trained + min(chunk, cfg.steps - step)
        seconds += time.perf_counter() - began


def _test(cfg: CameraStudyConfig, task: CameraTask) -> bool:
    from gamead.checkpoint import CHECKPOINT

    scenes = split_scenes(cfg.data, cfg.train_per_family, cfg.val_per_family)["test"]
    run = camera_run_dir(cfg, task.variant, task.seed)
    path = run / TEST_METRICS
    cached = json.loads(path.read_text()) if path.is_file() else {}
    model, model_cfg, step = _load(run / CHECKPOINT)
    if cached.get("step") == step and cached.get("scenes") == scenes and cached.get("max_range") == cfg.max_range:
        return False
    write_json({**_evaluate(cfg, model, model_cfg, step, scenes, losses=False), "scenes": scenes,
                "max_range": cfg.max_range}, path)  # fmt: skip
    return True


# --- the scheduler and the report -----------------------------------------------------------------------------------


@holds_lock(lambda a: a["cfg"].root, "camera-study")
def run_camera_study(cfg: CameraStudyConfig, command: str = "", progress: bool = True,
                     stop_after: float | None = None) -> dict[str, Any]:  # fmt: skip
    """Run every unfinished task; rewrite the report as tasks finish; return the report's data."""
    check_camera_store(cfg.data)
    check_camera_models(cfg)
    splits = check_split(cfg, record=True)
    training_view(cfg.data, splits["train"], cfg.root / "train_store")  # once, before the workers race to it
    append_start(cfg.root, command)
    rewrite = functools.partial(write_camera_report, cfg, command)
    failed = run_tasks(camera_plan(cfg), functools.partial(run_camera_task, cfg), cfg.workers, cfg.root, rewrite,
                       progress, stop_after, label="camera-study")  # fmt: skip
    report = write_camera_report(cfg, command)
    if failed:
        report["failed"] = failed
    return report


def _num(value: Any) -> float:
    """A metric read back from JSON, where NaN (no GT of a class) was written as null."""
    return float("nan") if value is None else float(value)


def _headline(metrics: Mapping[str, Any]) -> dict[str, float]:
    det = metrics["detection_ap"]
    return {**{key: _num(det.get(key)) for key, _ in HEADLINE}, "map_mAP": _num(metrics["map"]["mAP"])}


def gather_camera(cfg: CameraStudyConfig, command: str = "") -> dict[str, Any]:
    """Everything the report shows, from what is on disk."""
    from gamead.train import LOSS_LOG

    splits = split_scenes(cfg.data, cfg.train_per_family, cfg.val_per_family)
    runs: dict[str, dict[str, Any]] = {}
    for variant in cfg.variants:
        for seed in cfg.seeds:
            run = camera_run_dir(cfg, variant, seed)
            train_curve = chunk_means(read_json(run / LOSS_LOG) or [], cfg.chunk)
            val = [{"step": r["step"], **_headline(r), "loss": r.get("loss", {}).get("total")}
                   for r in read_json(run / VAL_CURVE) or []]  # fmt: skip
            test = read_json(run / TEST_METRICS)
            runs[f"{variant}-seed{seed}"] = {
                "variant": variant, "seed": seed, "train_curve": train_curve, "val_curve": val,
                "test": None if test is None else {"step": test["step"], **_headline(test),
                                                   "num_gt": test["detection_ap"]["num_gt"]},
            }  # fmt: skip
    keys = [k for k, _ in HEADLINE] + ["map_mAP"]
    table: dict[str, Any] = {}
    for variant in cfg.variants:
        per_seed = {s: runs[f"{variant}-seed{s}"]["test"] for s in cfg.seeds if runs[f"{variant}-seed{s}"]["test"]}
        ref = {s: runs[f"{REFERENCE}-seed{s}"]["test"] for s in cfg.seeds}
        row: dict[str, Any] = {"seeds": sorted(per_seed)}
        for key in keys:
            values = [per_seed[s][key] for s in sorted(per_seed)]
            diffs = [per_seed[s][key] - ref[s][key] for s in sorted(per_seed) if ref.get(s)]
            row[key] = {"mean": finite_mean(values), "per_seed": values,
                        "diff_mean": finite_mean(diffs), "diff_per_seed": diffs}  # fmt: skip
        table[variant] = row
    timings = [json.loads(line) for line in (cfg.root / "timings.jsonl").read_text().splitlines()] \
        if (cfg.root / "timings.jsonl").is_file() else []  # fmt: skip
    samples_per_s = [t["steps"] * cfg.batch_size / t["train_seconds"] for t in timings
                     if t.get("steps") and t.get("train_seconds", 0) > 0]  # fmt: skip
    starts = (cfg.root / "starts.jsonl").read_text().splitlines() if (cfg.root / "starts.jsonl").is_file() else []
    return {
        "config": dataclasses.asdict(cfg), "commit": code_commit(), "command": command,
        "starts": [json.loads(line) for line in starts],
        "split": {name: len(ids) for name, ids in splits.items()},
        "runs": runs, "table": table, "timings": timings,
        "samples_per_s": {"median": float(np.median(samples_per_s)) if samples_per_s else None,
                          "chunks": len(samples_per_s)},
        "planning": gather_planning(cfg),
    }  # fmt: skip


def write_camera_report(cfg: CameraStudyConfig, command: str = "") -> dict[str, Any]:
    """RESULTS/camera_study.json, camera_study_curves.png and camera_study.md, each written atomically."""
    data = gather_camera(cfg, command)
    results = Path(cfg.results)
    results.mkdir(parents=True, exist_ok=True)
    write_json(data, results / "camera_study.json")
    curves = _plot(data, results / "camera_study_curves.png")
    with atomic_open(results / "camera_study.md", "w") as handle:
        handle.write(camera_markdown(data, curves))
    if data["planning"] is not None:
        write_json(data["planning"]["comparisons"], results / "camera_drive.json")
        with atomic_open(results / "camera_drive.md", "w") as handle:
            handle.write(drive_report(data))
    return data


def drive_report(data: Mapping[str, Any]) -> str:
    """RESULTS/camera_drive.md: the camera planners' closed loop and its paired comparisons, with what made them."""
    cfg, planning = data["config"], data["planning"]
    drive_seconds = sum(t["seconds"] for t in data["timings"] if t["task"].startswith("drive "))
    lines = [
        "# Driving from images: camera GameAD against its baseline on the same perception", "",
        f"Made by `gamead camera-study` at commit `{data['commit']}`: `{data['command'] or '(called from Python)'}`. "
        f"Preset `{cfg['preset']}`: stage 1 {cfg['steps']} steps, stage 2 and the object twins {cfg['plan_steps']} "
        f"steps, batch {cfg['batch_size']}, training seeds {cfg['seeds']}. Closed-loop wall time of the drive tasks: "
        f"{drive_seconds:.0f} s. camera_drive.json lists every comparison below.", "",
    ]  # fmt: skip
    return "\n".join([*lines, *drive_markdown(planning)])


def camera_markdown(data: Mapping[str, Any], curves: Path | None) -> str:
    cfg = data["config"]
    names = [label for _, label in HEADLINE] + ["map mAP"]
    keys = [k for k, _ in HEADLINE] + ["map_mAP"]
    lines = [
        "# Camera-mode perception on the world's cameras: RTA off, on and bidirectional", "",
        f"Preset `{cfg['preset']}` stage 1, {cfg['steps']} steps at batch {cfg['batch_size']}, training seeds "
        f"{cfg['seeds']}. Scenes: {data['split']['train']} training, {data['split']['val']} validation (the curves), "
        f"{data['split']['test']} test (this table). Detection AP by centre distance within {cfg['max_range']:g} m "
        "(gamead.metrics.center_ap: the devkit's matching and AP; vehicle AP = mean over the vehicle classes with GT); "
        "map AP by Chamfer distance (0.5 / 1 / 1.5 m).", "",
        "## Test scenes (mean over seeds; per seed in brackets)", "",
        "| variant | seeds | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names),
    ]  # fmt: skip
    for variant, row in data["table"].items():
        cells = [f"{cell(row[k]['mean'])} [{', '.join(cell(v) for v in row[k]['per_seed'])}]" for k in keys]
        lines.append(f"| {variant} | {len(row['seeds'])} | " + " | ".join(cells) + " |")
    lines += ["", f"## Difference to {REFERENCE} at the same training seed (mean; per seed in brackets)", "",
              "| variant | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]  # fmt: skip
    for variant, row in data["table"].items():
        if variant == REFERENCE:
            continue
        cells = [f"{cell(row[k]['diff_mean'], signed=True)} "
                 f"[{', '.join(cell(v, signed=True) for v in row[k]['diff_per_seed'])}]" for k in keys]  # fmt: skip
        lines.append(f"| {variant} | " + " | ".join(cells) + " |")
    lines += ["", "With two or three training seeds the per-seed differences are the evidence; no interval is "
              "claimed from so few.", ""]  # fmt: skip
    if curves is not None:
        lines += [f"![train and validation curves]({curves.name})", ""]
    if data.get("planning"):
        lines += planning_markdown(data["planning"])
    rate = data["samples_per_s"]["median"]
    lines += ["## Timings", "", f"Training throughput: {cell(rate, 2)} samples/s per worker (median over "
              f"{data['samples_per_s']['chunks']} training runs' parts, one thread each).", "",
              "| task | seconds | finished |", "|---|---|---|"]  # fmt: skip
    lines += [f"| {t['task']} | {t['seconds']:.0f} | {t.get('finished', '')} |" for t in data["timings"]]
    by = lambda command: f"`{command}`" if command else "a call from Python"  # noqa: E731
    lines += ["", "## Commands", "", f"Report written at commit `{data['commit']}` by {by(data['command'])}.", ""]
    lines += [f"- {by(s['command'])} (commit {s['commit']}, {s['started']})" for s in data["starts"]]
    return "\n".join(lines) + "\n"


def _plot(data: Mapping[str, Any], path: Path) -> Path | None:
    runs = [r for r in data["runs"].values() if r["val_curve"] or r["train_curve"]]
    if not runs:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    colours = dict(zip(CAMERA_VARIANTS, ("tab:grey", "tab:blue", "tab:orange")))
    for r in runs:
        style = {"color": colours[r["variant"]], "linestyle": "-" if r["seed"] == data["config"]["seeds"][0] else "--",
                 "label": f"{r['variant']} seed {r['seed']}"}  # fmt: skip
        if r["train_curve"]:
            axes[0].plot(*zip(*r["train_curve"]), **style)
        val = r["val_curve"]
        if val:
            steps = [v["step"] for v in val]
            axes[0].plot(steps, [v["loss"] for v in val], marker="o", **{**style, "label": None})
            axes[1].plot(steps, [v["vehicle_AP"] for v in val], marker="o", **style)
            axes[2].plot(steps, [v["map_mAP"] for v in val], marker="o", **style)
    for ax, title in zip(axes, ("loss (lines: train, chunk means; dots: validation)", "validation vehicle AP",
                                "validation map mAP")):  # fmt: skip
        ax.set_title(title)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(path)
    return path
