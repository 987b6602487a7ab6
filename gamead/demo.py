"""`gamead demo`: the README's main job, end to end on a laptop CPU.

1. record a small world dataset with the look-ahead expert (gamead.data.record);
2. train GameAD and the SparseDrive baseline (every GameAD module off) in object mode on the same scenes, seed and
   number of steps (gamead.train);
3. evaluate both open loop on held-out scenes beside two reference planners (the expert's own drive, i.e. the GT,
   and constant velocity), and closed loop in the world beside the expert (gamead.sim.closed_loop);
4. print one comparison table and write a report folder: report.md, results.json, BEV scenes with plans, forecasts
   and each plan mode's top-risk agents, MRSA attention heatmaps against the baseline's attention (the paper's
   Fig. 4), a risk matrix, and training curves.

Every stage resumes: re-running the demo skips recorded scenes, continues training from the checkpoints and skips
finished closed-loop episodes. A larger `--steps` extends the trained models; a smaller one, or another preset or seed
than the models were trained with, is refused before any work. `--retrain` discards the trained models (not the data)
and trains again. The report states what each model was actually trained for, read from its checkpoint.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gamead.io import tree_differences, write_json

VARIANTS: tuple[str, ...] = ("GameAD", "SparseDrive")


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """What the demo runs. The defaults fit in about 15 minutes on 2 cores.

    Attributes:
        family: world scenario family (intersection, roundabout, merge, highway).
        train_scenes: recorded scenes used for training.
        val_scenes: further recorded scenes held out for open-loop evaluation and pictures.
        preset: model preset (gamead.config) trained for both variants.
        steps: training steps per variant.
        closed_loop_episodes: closed-loop episodes per planner (seeds disjoint from the recorded scenes).
        closed_loop_seed: seed of the first closed-loop episode.
        workers: processes for recording.
        seed: recording and training seed.
        pictures: number of validation frames drawn as BEV scenes and attention heatmaps.
        episode_keyframes: keyframes per recorded scene and per closed-loop episode (40 = 20 s).
    """

    family: str = "intersection"
    train_scenes: int = 40
    val_scenes: int = 8
    preset: str = "tiny-object"
    steps: int = 2000
    closed_loop_episodes: int = 20
    closed_loop_seed: int = 100_000
    workers: int = 2
    seed: int = 0
    pictures: int = 3
    episode_keyframes: int = 40

    def __post_init__(self) -> None:
        from gamead.world.families import FAMILIES

        if self.family not in FAMILIES:
            raise ValueError(f"--family: expected one of {FAMILIES}, got {self.family!r}")
        for field, flag, least in _BOUNDS:
            value = getattr(self, field)
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                name = f"demo.{field}" + (f" ({flag})" if flag else "")
                raise ValueError(f"{name}: expected an integer >= {least}, got {value!r}")
        _check_preset(self.preset)

    @property
    def world_overrides(self) -> dict[str, Any]:
        return {"episode_keyframes": self.episode_keyframes}


_BOUNDS: tuple[tuple[str, str, int], ...] = (
    ("train_scenes", "--train-scenes", 1),
    ("val_scenes", "--val-scenes", 1),
    ("steps", "--steps", 1),
    ("closed_loop_episodes", "--episodes", 1),
    ("closed_loop_seed", "", 0),
    ("workers", "--workers", 1),
    ("seed", "", 0),
    ("pictures", "", 0),
    ("episode_keyframes", "", 1),
)
"""(DemoConfig field, its `gamead demo` flag or "", least value)."""


def _check_preset(preset: str) -> None:
    """The preset must name an object-mode config (the demo records no camera images)."""
    from gamead.config import PRESETS, get_config

    objects = sorted(name for name, make in PRESETS.items() if make().mode == "object")
    if preset not in PRESETS and not os.path.isfile(preset):
        raise ValueError(f"--preset {preset!r}: expected one of {objects} or an object-mode config .json path")
    try:
        mode = get_config(preset).mode
    except (TypeError, ValueError) as err:
        raise ValueError(f"--preset {preset!r}: {err}") from err
    if mode != "object":
        raise ValueError(f"--preset {preset!r}: the demo trains in object mode; expected one of {objects}")


def variant_config(name: str, cfg: DemoConfig):
    """The ExperimentConfig of a demo variant: GameAD (modules as the preset has them) or the SparseDrive baseline."""
    from gamead.config import get_config

    exp = get_config(cfg.preset).replace(train__steps=cfg.steps, train__seed=cfg.seed)
    if name == "SparseDrive":
        exp = exp.replace(modules=exp.modules.baseline())
    return exp


def _stage(title: str) -> Callable[[], None]:
    start = time.perf_counter()
    print(f"\n== {title}", flush=True)
    return lambda: print(f"   done in {time.perf_counter() - start:.0f} s", flush=True)


def record(out: Path, cfg: DemoConfig, progress: bool) -> tuple[list[str], list[str]]:
    """Record (or resume) the demo dataset; returns (train scene ids, validation scene ids)."""
    from gamead.data.record import record_dataset, scene_id

    total = cfg.train_scenes + cfg.val_scenes
    result = record_dataset(cfg.family, total, out, workers=cfg.workers, seed=cfg.seed,
                            world_overrides=cfg.world_overrides, progress=progress)  # fmt: skip
    stats = result["stats"].get(cfg.family, result["stats"])
    print(f"   recorded {len(result['recorded'])}, reused {len(result['skipped'])}; expert: {stats}")
    ids = [scene_id(cfg.family, i) for i in range(total)]
    return ids[: cfg.train_scenes], ids[cfg.train_scenes :]


def train_variants(
    data: Path, runs: Path, train_ids: Sequence[str], cfg: DemoConfig, progress: bool
) -> dict[str, Path]:
    """Train (or resume) both variants on the same scenes; returns their checkpoint paths."""
    from gamead.data.anchors import compute_anchors, load_anchors, save_anchors
    from gamead.train import train

    cached = data / "anchors.npz"  # one set of k-means anchors for both variants, computed once
    if not cached.is_file():
        save_anchors(compute_anchors(data, progress=progress), cached)
    anchors = load_anchors(cached)
    checkpoints = {}
    for name in VARIANTS:
        result = train(variant_config(name, cfg), data, runs / name, resume=True, scenes=train_ids,
                       anchors=anchors, progress=progress, steps=cfg.steps)  # fmt: skip
        last = result.losses[-1] if result.losses else {}
        print(f"   {name}: step {result.step}, last loss {last.get('total', float('nan')):.3f}")
        checkpoints[name] = result.checkpoint
    return checkpoints


def check_runs(runs: Path, cfg: DemoConfig) -> None:
    """Before any work: refuse trained variants that `cfg` cannot resume (a config other than the one asked for, or a
    step count above cfg.steps); a smaller step count is fine (the run is extended)."""
    from gamead.checkpoint import CHECKPOINT, checkpoint_config, load_checkpoint

    for name in VARIANTS:
        path = runs / name / CHECKPOINT
        if not path.is_file():
            continue
        state = load_checkpoint(path)
        reached = int(state["step"])
        if reached > cfg.steps:
            raise ValueError(f"--steps {cfg.steps}: {path} is already trained to step {reached}; pass --steps >= "
                             f"{reached} to reuse or extend it, or --retrain to train again")  # fmt: skip
        trained = checkpoint_config(state, path).replace(train__steps=cfg.steps)
        differs = tree_differences(trained.to_dict(), variant_config(name, cfg).to_dict())
        if differs:
            raise ValueError(f"{path}: trained with another config than preset {cfg.preset!r} and seed {cfg.seed} "
                             f"give (differs in {differs}); pass --retrain to train again")  # fmt: skip


def trained_runs(checkpoints: Mapping[str, Path]) -> dict[str, dict[str, Any]]:
    """What each variant was actually trained for, read from its checkpoint: step reached, preset, seed."""
    from gamead.checkpoint import checkpoint_config, load_checkpoint

    runs = {}
    for name, path in checkpoints.items():
        state = load_checkpoint(path)
        exp = checkpoint_config(state, path)
        runs[name] = {"step": int(state["step"]), "preset": exp.name, "seed": exp.train.seed, "checkpoint": str(path)}
    return runs


def reference_rows(data: Path, val_ids: Sequence[str], planner: str) -> dict[str, np.ndarray]:
    """Planning-results rows of a data-free planner on the validation scenes: "expert" (the GT drive) or "cv"."""
    from gamead.data.loader import FrameDataset, collate_indexed
    from gamead.evaluate import result_rows
    from gamead.types import KEYFRAME_DT, PLAN_STEPS, EgoStatusIndex

    dataset = FrameDataset(data, scenes=val_ids, cameras=False)
    batch = collate_indexed([(dataset[i], False) for i in range(len(dataset))])
    if planner == "expert":
        plan = batch.ego_future
    else:
        velocity = batch.ego_status[:, [EgoStatusIndex.VEL_X, EgoStatusIndex.VEL_Y]]  # (B, 2)
        steps = KEYFRAME_DT * torch.arange(1, PLAN_STEPS + 1, dtype=torch.float32)
        plan = velocity[:, None] * steps[None, :, None]  # (B, T, 2)
    return result_rows(batch, plan, list(range(len(dataset))))


def open_loop(data: Path, out: Path, val_ids: Sequence[str], checkpoints: Mapping[str, Path]) -> dict[str, dict]:
    """Open-loop metrics (cumulative convention) of the reference planners and both variants."""
    from gamead.evaluate import evaluate
    from gamead.io import write_npz
    from gamead.metrics import planning

    results = {}
    for name in ("expert", "cv"):
        path = out / name / "planning.npz"
        write_npz(path, **reference_rows(data, val_ids, name))
        results[name] = planning.evaluate_planning(planning.load_results(path))
        planning.write_json(results[name], out / name / "metrics.json")
    for name, ckpt in checkpoints.items():
        results[name] = evaluate(ckpt, data, out / name, scenes=val_ids, progress=False)
    return results


def _closed_loop_run(out: Path, name: str, spec: str, cfg: DemoConfig):
    from gamead.sim.closed_loop import ClosedLoopConfig

    return ClosedLoopConfig(planner=spec, family=cfg.family, out=str(out / name), episodes=cfg.closed_loop_episodes,
                            seed=cfg.closed_loop_seed, world_overrides=cfg.world_overrides)  # fmt: skip


def paired_difference(out: Path, checkpoints: Mapping[str, Path], cfg: DemoConfig) -> dict[str, Any]:
    """GameAD minus SparseDrive on the same closed-loop seeds (gamead.metrics.paired.paired_difference, SparseDrive
    as A and GameAD as B): per score the mean difference with its bootstrap 95 % CI over the paired episodes, and
    the exact McNemar test on collisions (only_b: only GameAD collides, only_a: only the baseline). A failed episode
    counts 0 (DS, RC) and as no collision, as in the study."""
    from gamead.metrics import paired
    from gamead.sim.closed_loop import finished_episodes

    mine, base = (finished_episodes(_closed_loop_run(out, n, str(checkpoints[n]), cfg)) for n in VARIANTS)
    return paired.paired_difference({0: (base, mine)})


def paired_table(paired: Mapping[str, Any]) -> str:
    """The paired GameAD - SparseDrive row in markdown."""
    head = ["paired (same seeds)", "episodes"] + [f"Δ{row['label']} [95 % CI]" for row in paired["scores"].values()]
    head.append("McNemar b / c, p")
    cells = ["GameAD − SparseDrive", str(paired["pairs"])]
    cells += [_ci(dict(row, n=paired["pairs"])) for row in paired["scores"].values()]
    mc = paired["mcnemar"]
    cells.append(f"{mc['only_b']} / {mc['only_a']}, {mc['p']:.3g}")
    return "\n".join(["| " + " | ".join(head) + " |", "|" + "---|" * len(head), "| " + " | ".join(cells) + " |"])


def closed_loop(out: Path, checkpoints: Mapping[str, Path], cfg: DemoConfig, progress: bool) -> dict[str, dict]:
    """Closed-loop episodes of the expert and both variants on the same seeds. Each run resumes its JSONL when it
    holds episodes of the same planner and world (run key); episodes of a model since extended or retrained are moved
    aside (`*.stale-*`) and driven again."""
    from gamead.sim.closed_loop import run_closed_loop

    planners = {"expert": "expert", "cv": "cv", **{k: str(v) for k, v in checkpoints.items()}}
    summaries = {}
    for name, spec in planners.items():
        summaries[name] = run_closed_loop(_closed_loop_run(out, name, spec, cfg), progress=progress, restart=True)
    return summaries


# --- report -----------------------------------------------------------------------------------------------------------

OPEN_COLUMNS = (("L2_avg", "L2 m"), ("col_avg", "col %"), ("PRE_avg", "PRE %"), ("TPC_aligned_avg", "TPC m"))
CLOSED_COLUMNS = (
    ("driving_score", "DS"),
    ("route_completion", "RC %"),
    ("collision", "col %"),
    ("success", "SR %"),
    ("pre", "PRE %"),
)


def _ci(row: Mapping[str, Any] | None) -> str:
    if not row or not row.get("n"):
        return "-"
    return f"{row['mean']:.1f} [{row['ci_low']:.1f}, {row['ci_high']:.1f}]"


def comparison_table(open_results: Mapping[str, dict], closed: Mapping[str, dict]) -> str:
    """One markdown table: open-loop columns (cumulative convention) and closed-loop means with 95 % CIs."""
    head = ["planner"] + [label for _, label in OPEN_COLUMNS] + [f"CL {label}" for _, label in CLOSED_COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name in ("expert", "cv", *VARIANTS):
        cells = [name]
        res = open_results.get(name, {})
        for key, _ in OPEN_COLUMNS:
            value = res.get(key)
            cells.append("-" if value is None or not np.isfinite(value) else f"{value:.3f}")
        scores = closed.get(name, {}).get("scores", {})
        cells += [_ci(scores.get(key)) for key, _ in CLOSED_COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def pictures(
    data: Path, report: Path, val_ids: Sequence[str], checkpoints: Mapping[str, Path], count: int
) -> list[Path]:
    """BEV scenes (both variants side by side), attention heatmaps and GameAD's risk matrix for `count` frames."""
    import matplotlib.pyplot as plt

    from gamead.checkpoint import model_from_checkpoint
    from gamead.data.loader import FrameDataset
    from gamead.types import collate
    from gamead.viz import plots

    models = {name: model_from_checkpoint(path)[0].eval() for name, path in checkpoints.items()}
    dataset = FrameDataset(data, scenes=val_ids, cameras=False)
    busiest = np.argsort([-_nearby_agents(dataset[i]) for i in range(len(dataset))], kind="stable")[:count]
    written = []
    for rank, index in enumerate(sorted(busiest.tolist())):
        frame = dataset[index]
        with torch.no_grad():
            outputs = {name: model(collate([frame]), None)[0].planner for name, model in models.items()}
        fig, axes = plt.subplots(1, len(models), figsize=(5 * len(models), 6))
        for ax, (name, out) in zip(np.atleast_1d(axes), outputs.items()):
            _draw_variant(ax, frame, name, out)
        written.append(plots.save_figure(fig, report / f"bev_{rank}.png"))
        attention = {
            f"{name} ({'MRSA' if name == 'GameAD' else 'plain cross-attention'})": _per_mode(out.attention, out, frame)
            for name, out in outputs.items()
        }
        labels = [str(int(t)) for t in frame.agent_track_id]
        written.append(plots.plot_attention(attention, report / f"attention_{rank}.png", labels))
        if "GameAD" in outputs:
            risk = _per_mode(outputs["GameAD"].risk, outputs["GameAD"], frame)
            written.append(plots.plot_risk_matrix(risk, report / f"risk_{rank}.png"))
    return written


def _draw_variant(ax, frame, name: str, out) -> None:
    """One variant's BEV panel: its command's modes, the chosen plan, forecasts, agents by chosen-mode attention."""
    from gamead.viz import plots

    n = frame.num_agents
    attn = out.attention[0, out.chosen_index[0], :n].numpy()  # (N,)
    plots.draw_bev(
        ax,
        frame,
        plans=out.command_plans[0].numpy(),
        plan_scores=out.command_scores[0].numpy(),
        chosen=out.plan[0].numpy(),
        motion=out.final.motion[0, :n].numpy(),
        motion_scores=out.final.motion_score[0, :n].numpy(),
        highlight=attn / max(float(attn.max(initial=0.0)), 1e-9),
        title=f"{name}: {frame.scene_id} t={frame.frame_index}\nred: the chosen mode's attention",
    )


def _nearby_agents(frame, extent: float = 30.0) -> int:
    """Agents within `extent` metres (|x| and |y|) of the ego: what a BEV picture shows."""
    return int((np.abs(frame.agent_boxes[:, :2]) <= extent).all(1).sum())


def _per_mode(values: torch.Tensor, out, frame) -> np.ndarray:
    """(modes, N) rows of a (1, P, N') tensor for the frame's command's modes and its real agents."""
    return values[0, _command_modes(out, frame), : frame.num_agents].numpy()


def _command_modes(out, frame) -> list[int]:
    """Indices into P of the frame's command's modes (P is command-major)."""
    modes = out.command_plans.shape[1]
    return list(range(int(frame.command) * modes, (int(frame.command) + 1) * modes))


def training_curves(runs: Path, report: Path) -> Path | None:
    """Total training loss of both variants against the step."""
    from gamead.viz import plots

    curves = {}
    for name in VARIANTS:
        path = runs / name / "losses.json"
        if path.is_file():
            history = json.loads(path.read_text())
            curves[name] = [(int(h["step"]), float(h["total"])) for h in history if "total" in h]
    return plots.plot_curves(curves, report / "training_curves.png", "training loss (total)") if curves else None


def write_report(
    report: Path,
    table: str,
    cfg: DemoConfig,
    trained: Mapping[str, Mapping[str, Any]],
    figures: Sequence[Path],
    seconds: float,
) -> Path:
    """report.md; `trained` (trained_runs) states each model's step count and preset as its checkpoint has them."""
    models = "; ".join(f"{name} trained for {run['step']} steps (preset `{run['preset']}`, seed {run['seed']})"
                       for name, run in trained.items())  # fmt: skip
    lines = [
        "# gamead demo report",
        "",
        f"World family `{cfg.family}`: {cfg.train_scenes} training and {cfg.val_scenes} held-out scenes recorded by "
        f"the expert; {models}, as their checkpoints record; "
        f"{cfg.closed_loop_episodes} closed-loop episodes per planner (seeds from {cfg.closed_loop_seed}).",
        "",
        "Open loop on the held-out scenes, cumulative convention (SparseDrive/VAD), GT command, PRE with tau = 2 s and "
        "sigma = 5 m. `expert` replays the GT drive (L2 = 0 by definition). Closed loop (CL): mean and bootstrap "
        "95 % confidence interval over episodes; the paired row is GameAD minus the baseline on the same episode seeds "
        "(bootstrap 95 % CI over the pairs; exact McNemar test on collisions, b = only GameAD collides).",
        "",
        table,
        "",
        f"Total time: {seconds:.0f} s.",
        "",
    ]
    lines += [f"![{p.stem}]({p.name})" for p in figures]
    path = report / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def run_demo(out: str | Path, cfg: DemoConfig | None = None, retrain: bool = False, progress: bool = True) -> dict:
    """Run every stage (resuming finished work); returns the results written to out/results.json."""
    cfg = cfg or DemoConfig()
    out = Path(out)
    data, runs, report = out / "data", out / "runs", out / "report"
    start = time.perf_counter()
    if retrain and runs.exists():
        shutil.rmtree(runs)
        shutil.rmtree(out / "open_loop", ignore_errors=True)
        shutil.rmtree(out / "closed_loop", ignore_errors=True)
    check_runs(runs, cfg)
    done = _stage(f"1/5 record {cfg.train_scenes + cfg.val_scenes} {cfg.family} scenes with the expert")
    train_ids, val_ids = record(data, cfg, progress)
    done()
    done = _stage(f"2/5 train GameAD and the SparseDrive baseline ({cfg.preset}, to step {cfg.steps} each)")
    checkpoints = train_variants(data, runs, train_ids, cfg, progress)
    trained = trained_runs(checkpoints)
    done()
    done = _stage(f"3/5 open-loop evaluation on {len(val_ids)} held-out scenes")
    open_results = open_loop(data, out / "open_loop", val_ids, checkpoints)
    done()
    done = _stage(f"4/5 closed loop: {cfg.closed_loop_episodes} episodes per planner")
    closed = closed_loop(out / "closed_loop", checkpoints, cfg, progress)
    done()
    done = _stage("5/5 report")
    report.mkdir(parents=True, exist_ok=True)
    figures = pictures(data, report, val_ids, checkpoints, cfg.pictures)
    curves = training_curves(runs, report)
    figures += [curves] if curves else []
    paired = paired_difference(out / "closed_loop", checkpoints, cfg)
    table = comparison_table(open_results, closed) + "\n\n" + paired_table(paired)
    seconds = time.perf_counter() - start
    path = write_report(report, table, cfg, trained, figures, seconds)
    results = {"config": dataclasses.asdict(cfg), "trained": trained, "open_loop": open_results,
               "closed_loop": closed, "paired": paired, "seconds": seconds}  # fmt: skip
    write_json(results, out / "results.json")
    done()
    print("\n" + table + f"\n\nreport: {path}  ({len(figures)} pictures)")
    return results
