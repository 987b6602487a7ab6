"""`gamead study`: GameAD against its SparseDrive baseline and each module switched off, paired, in the world.

One command plans every run and resumes after a kill: a finished model, evaluation or episode is never redone.

1. **Data.** A record store (`gamead record --family all ...`) split by scene index within each family: the first
   `train_per_family` scenes train, the next `val_per_family` are the validation split (held-out loss curves, the
   choice of defaults), every later scene is the held-out test split the tables report. k-means anchors are computed
   from a view of the store holding only the training scenes.
2. **Training.** Every (variant, training seed) trains the same preset, data and steps (only `ModulesConfig`
   differs) in chunks of `chunk` steps; after each chunk the loss on the validation scenes is appended to
   RUN/val_losses.json, so the report can show train and held-out curves.
3. **Open loop.** Each model on the test scenes (and on the validation scenes, for the choice of defaults) with
   collision-aware rescoring on and off; both metric conventions are read from the same results.
4. **Closed loop.** Each model drives the same episode seeds in every family (PID ego): the test seeds for the
   tables, disjoint validation seeds for choosing defaults. GameAD and the baseline at every training seed and
   `main_episodes` per family, the other variants at `other_seeds` and `other_episodes`; GameAD and the baseline also
   with rescoring off.
5. **Report.** results/study.md and study.json: per variant the open- and closed-loop scores, the paired difference
   to the baseline (same training seed, family and episode seed) with a bootstrap 95 % CI over training seeds and
   episodes, and an exact McNemar test on collisions; the choice of defaults on the validation split; train and
   held-out loss curves; the wall time of every part. The report is rewritten after every finished task, so a
   partial study always has an honest partial table.

Tasks run in `workers` processes (one thread each), in plan order as their inputs become ready.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import subprocess
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gamead.io import atomic_open, write_json
from gamead.metrics.closed_loop import mcnemar_exact, paired_bootstrap

# --- variants -------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Variant:
    """A study variant: the preset with these `ExperimentConfig.replace` changes.

    Attributes:
        name: run-directory and table name.
        changes: (replace key, value) pairs, e.g. ("modules__spa", None) switches SPA off.
        group: "main" (GameAD and the baseline), "ablation" (one module off) or "choice" (a candidate default,
            compared on the validation split).
        about: one line for the table.
    """

    name: str
    changes: tuple[tuple[str, Any], ...]
    group: str
    about: str


_OFF = None
VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant("gamead", (), "main", "every module on, the defaults"),
        Variant("baseline", (("modules__spa", _OFF), ("modules__mrsa", _OFF), ("modules__rces", _OFF)), "main",
                "SparseDrive: SPA, MRSA and RCES off"),
        Variant("no_spa", (("modules__spa", _OFF),), "ablation", "GameAD without SPA"),
        Variant("no_mrsa", (("modules__mrsa", _OFF),), "ablation", "GameAD without MRSA"),
        Variant("no_rces", (("modules__rces", _OFF),), "ablation", "GameAD without RCES"),
        Variant("beta_0", (("modules__mrsa__beta", 0.0),), "choice", "MRSA beta 0 (risk bias off)"),
        Variant("beta_0.5", (("modules__mrsa__beta", 0.5),), "choice", "MRSA beta 0.5"),
        Variant("beta_1", (("modules__mrsa__beta", 1.0),), "choice", "MRSA beta 1"),
        Variant("norm_per_sample", (("modules__mrsa__normalise", "per_sample"),), "choice",
                "MRSA risk normalised over the whole matrix (modes x agents)"),
        Variant("norm_absolute", (("modules__mrsa__normalise", "absolute"),), "choice",
                "MRSA absolute risk (no normalisation)"),
        Variant("rces_consistency", (("modules__rces__consistency_weight", 1.0),
                                     ("modules__rces__consistency_scale", "logit_spread")), "choice",
                "RCES consistency term on, scaled to the logits' spread"),
    )
}  # fmt: skip
"""Every variant the study knows; GameAD's defaults are the preset's (beta 2, per-mode normalisation, no RCES
consistency term)."""

BASELINE = "baseline"


def variant_config(preset: str, variant: str, seed: int, steps: int, batch_size: int):
    """The ExperimentConfig of a variant at a training seed."""
    from gamead.config import get_config

    if variant not in VARIANTS:
        raise ValueError(f"--variants: unknown variant {variant!r}; expected some of {sorted(VARIANTS)}")
    base = get_config(preset).replace(train__steps=steps, train__batch_size=batch_size, train__seed=seed)
    return base.replace(**dict(VARIANTS[variant].changes))


# --- configuration --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """What the study runs (the defaults are the issue-12 study at this machine's budget).

    Attributes:
        data: the record store (every family to study, recorded with the same seed).
        out: run directory: models, evaluations, episodes, timings.
        results: where study.md, study.json and the curves go.
        preset: object-mode preset every variant trains.
        steps, chunk, batch_size: training steps, steps between held-out loss evaluations, batch size.
        train_per_family, val_per_family: scene split by index within each family (the rest is the test split).
        variants: the variants to run (plan order: the main ones first).
        main_seeds: training seeds of the main variants (GameAD and the baseline).
        other_seeds: training seeds of the other variants.
        families: closed-loop families (None: every family in the store).
        test_seed, main_episodes, other_episodes: the first test episode seed; test episodes per family of the main
            and of the other variants.
        norescore_episodes: test episodes per family of the main variants at the first main seed with rescoring off.
        val_seed, val_episodes: the first validation episode seed and validation episodes per family (GameAD and the
            choice variants, first main seed).
        ego: closed-loop ego model.
        episode_keyframes: closed-loop episode length (None: the world's, 40 keyframes = 20 s).
        workers: processes running tasks at once.
    """

    data: str
    out: str = "runs/study"
    results: str = "results"
    preset: str = "small-object"
    steps: int = 3000
    chunk: int = 500
    batch_size: int = 8
    train_per_family: int = 64
    val_per_family: int = 8
    variants: tuple[str, ...] = tuple(VARIANTS)
    main_seeds: tuple[int, ...] = (0, 1, 2)
    other_seeds: tuple[int, ...] = (0,)
    families: tuple[str, ...] | None = None
    test_seed: int = 40_000
    main_episodes: int = 100
    other_episodes: int = 50
    norescore_episodes: int = 50
    val_seed: int = 30_000
    val_episodes: int = 30
    ego: str = "pid"
    episode_keyframes: int | None = None
    workers: int = 2

    def __post_init__(self) -> None:
        for name in ("steps", "chunk", "batch_size", "train_per_family", "val_per_family", "workers"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"study.{name} (--{name.replace('_', '-')}): expected an integer >= 1, got {value!r}")
        for name in ("main_episodes", "other_episodes", "norescore_episodes", "val_episodes", "test_seed", "val_seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"study.{name} (--{name.replace('_', '-')}): expected an integer >= 0, got {value!r}")
        unknown = [v for v in self.variants if v not in VARIANTS]
        if unknown:
            raise ValueError(f"--variants: unknown {unknown}; expected some of {sorted(VARIANTS)}")
        if BASELINE not in self.variants:
            raise ValueError(f"--variants: the study compares against {BASELINE!r}; include it")
        if not self.main_seeds:
            raise ValueError("--main-seeds: expected at least one training seed")
        if not set(self.other_seeds) <= set(self.main_seeds):
            raise ValueError(f"--other-seeds {self.other_seeds}: must be among --main-seeds {self.main_seeds} "
                             "(each variant is paired with the baseline of its training seed)")  # fmt: skip
        overlap = _overlap(self.test_seed, self._test_span(), self.val_seed, self.val_episodes)
        if overlap:
            raise ValueError(f"--val-seed {self.val_seed}: validation episode seeds overlap the test seeds ({overlap})")

    def _test_span(self) -> int:
        return max(self.main_episodes, self.other_episodes, self.norescore_episodes)

    def seeds_of(self, variant: str) -> tuple[int, ...]:
        return self.main_seeds if VARIANTS[variant].group == "main" else self.other_seeds

    @property
    def root(self) -> Path:
        return Path(self.out)


def _overlap(a: int, na: int, b: int, nb: int) -> str:
    low, high = max(a, b), min(a + na, b + nb)
    return f"seeds {low}..{high - 1}" if low < high else ""


# --- data split -----------------------------------------------------------------------------------------------------

_SCENE_ID = re.compile(r"^(?P<family>[a-z_]+)-(?P<index>\d+)$")


def split_scenes(data: str | os.PathLike, train_per_family: int, val_per_family: int) -> dict[str, list[str]]:
    """{"train", "val", "test": scene ids}: by index within each family (recorder ids `<family>-<index>`)."""
    from gamead.data.store import list_scenes

    splits: dict[str, list[str]] = {"train": [], "val": [], "test": []}
    scenes = list_scenes(data)
    if not scenes:
        raise ValueError(f"--data {data}: holds no complete scenes (record some with `gamead record`)")
    for scene in scenes:
        match = _SCENE_ID.match(scene)
        if match is None:
            raise ValueError(f"--data {data}: scene {scene!r} is not named <family>-<index> as the recorder names it")
        index = int(match["index"])
        split = "train" if index < train_per_family else "val" if index < train_per_family + val_per_family else "test"
        splits[split].append(scene)
    for name, ids in splits.items():
        if not ids:
            raise ValueError(f"--data {data}: no {name} scenes with --train-per-family {train_per_family} and "
                             f"--val-per-family {val_per_family} ({len(scenes)} scenes)")  # fmt: skip
    return splits


def store_families(scenes: Iterable[str]) -> list[str]:
    """The families of scene ids, in first-seen order."""
    return list(dict.fromkeys(_SCENE_ID.match(s)["family"] for s in scenes))  # type: ignore[index]


def training_view(data: str | os.PathLike, scenes: Sequence[str], view: Path) -> Path:
    """A store directory holding only `scenes` (symlinks) and their k-means anchors, so that neither training nor the
    anchors ever read a held-out scene."""
    from gamead.data.anchors import compute_anchors, save_anchors

    view.mkdir(parents=True, exist_ok=True)
    src = Path(data).resolve()
    if (src / "dataset.json").is_file() and not (view / "dataset.json").exists():
        (view / "dataset.json").write_bytes((src / "dataset.json").read_bytes())
    wanted = set(scenes)
    for link in view.iterdir():
        if link.is_symlink() and link.name not in wanted:
            raise ValueError(f"{view}: holds scene {link.name}, which is not a training scene of {data}; "
                             "this run directory belongs to another split (use another --out)")  # fmt: skip
    for scene in scenes:
        link = view / scene
        if not link.exists():
            os.symlink(src / scene, link, target_is_directory=True)
    anchors = view / "anchors.npz"
    if not anchors.is_file():
        save_anchors(compute_anchors(view, progress=False), anchors)
    return view


# --- tasks ----------------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Task:
    """One resumable unit of work: `kind` in train / open_loop / closed_loop, with what it needs."""

    kind: str
    variant: str
    seed: int
    split: str = ""
    family: str = ""
    episodes: int = 0
    first_seed: int = 0
    rescore: bool = True

    @property
    def name(self) -> str:
        parts = [self.kind, f"{self.variant}-seed{self.seed}", self.split, self.family]
        return " ".join(p for p in parts if p) + ("" if self.rescore else " norescore")

    @property
    def needs(self) -> str | None:
        """The train task's name this task waits for."""
        return None if self.kind == "train" else Task("train", self.variant, self.seed).name


def run_dir(cfg: StudyConfig, variant: str, seed: int) -> Path:
    return cfg.root / "models" / f"{variant}-seed{seed}"


def plan(cfg: StudyConfig, families: Sequence[str]) -> list[Task]:
    """Every task of the study, in the order they should run: the main comparison first (training seed by training
    seed, so that a cut-short study has whole paired seeds), then the ablations, then the candidate defaults."""
    order = [v for g in ("main", "ablation", "choice") for v in cfg.variants if VARIANTS[v].group == g]
    tasks: list[Task] = []
    first_main = cfg.main_seeds[0]
    for seed in cfg.main_seeds:
        for variant in order:
            if seed not in cfg.seeds_of(variant):
                continue
            group = VARIANTS[variant].group
            tasks.append(Task("train", variant, seed))
            for split in ("test", "val"):
                tasks += [Task("open_loop", variant, seed, split, rescore=r) for r in (True, False)]
            episodes = cfg.main_episodes if group == "main" else cfg.other_episodes
            tasks += [Task("closed_loop", variant, seed, "test", f, episodes, cfg.test_seed) for f in families]
            if group == "main" and seed == first_main and cfg.norescore_episodes:
                tasks += [Task("closed_loop", variant, seed, "test", f, cfg.norescore_episodes, cfg.test_seed, False)
                          for f in families]  # fmt: skip
            if (variant == "gamead" or group == "choice") and seed == first_main and cfg.val_episodes:
                tasks += [Task("closed_loop", variant, seed, "val", f, cfg.val_episodes, cfg.val_seed)
                          for f in families]  # fmt: skip
    order_index = {v: i for i, v in enumerate(order)}
    groups = ("main", "ablation", "choice")

    def priority(t: Task) -> tuple:
        """The main comparison (trained, driven on the test seeds, open loop) seed by seed, then its rescoring-off and
        validation runs, then the ablations, then the candidates; paired runs of one family side by side."""
        group = groups.index(VARIANTS[t.variant].group)
        stage = STAGES.index(_stage(t))
        family = families.index(t.family) if t.family else -1
        return (group, stage > 2, cfg.main_seeds.index(t.seed), stage, family, order_index[t.variant])

    return sorted(tasks, key=priority)


STAGES = ("train", "closed_loop test", "open_loop", "closed_loop test norescore", "closed_loop val")


def _stage(task: Task) -> str:
    if task.kind != "closed_loop":
        return task.kind
    return f"closed_loop {task.split}" + ("" if task.rescore else " norescore")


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


VAL_LOSSES = "val_losses.json"


def _open_loop(cfg: StudyConfig, task: Task) -> bool:
    """Open-loop results of one model on one split (rescoring on or off), cached on the step and the scene list."""
    from gamead.checkpoint import CHECKPOINT
    from gamead.evaluate import METRICS_JSON, evaluate

    scenes = split_scenes(cfg.data, cfg.train_per_family, cfg.val_per_family)[task.split]
    ckpt = run_dir(cfg, task.variant, task.seed) / CHECKPOINT
    out = open_loop_dir(cfg, task)
    cached = json.loads((out / METRICS_JSON).read_text()) if (out / METRICS_JSON).is_file() else {}
    if cached.get("step") == cfg.steps and cached.get("study_scenes") == scenes:
        return False
    metrics = evaluate(ckpt, cfg.data, out, scenes=scenes, progress=False, rescore=task.rescore)
    write_json({**metrics, "study_scenes": scenes}, out / METRICS_JSON)
    return True


def open_loop_dir(cfg: StudyConfig, task: Task) -> Path:
    return run_dir(cfg, task.variant, task.seed) / (f"eval_{task.split}" + ("" if task.rescore else "_norescore"))


def closed_loop_config(cfg: StudyConfig, task: Task):
    """The ClosedLoopConfig of a closed-loop task (episodes under OUT/closed_loop/<split>/)."""
    from gamead.checkpoint import CHECKPOINT
    from gamead.sim.closed_loop import ClosedLoopConfig

    overrides = {} if cfg.episode_keyframes is None else {"episode_keyframes": cfg.episode_keyframes}
    return ClosedLoopConfig(planner=str(run_dir(cfg, task.variant, task.seed) / CHECKPOINT), family=task.family,
                            out=str(cfg.root / "closed_loop" / task.split), episodes=task.episodes,
                            seed=task.first_seed, ego=cfg.ego, rescore=task.rescore,
                            world_overrides=overrides)  # fmt: skip


def _closed_loop(cfg: StudyConfig, task: Task) -> bool:
    """Drive the task's unfinished episodes (a model retrained since moves its old episodes aside)."""
    from gamead.sim.closed_loop import episode_history, pending_seeds, run_closed_loop

    run = closed_loop_config(cfg, task)
    todo = pending_seeds(run, episode_history(run))
    run_closed_loop(run, progress=False, restart=True)
    return bool(todo)


# --- the scheduler --------------------------------------------------------------------------------------------------


def run_study(cfg: StudyConfig, command: str = "", progress: bool = True, stop_after: float | None = None) -> dict:
    """Run every unfinished task of the plan in cfg.workers processes, rewriting the report after each; returns the
    report's data. `stop_after` (seconds): start no new task after this much wall time (the running ones finish)."""
    import concurrent.futures as cf
    import multiprocessing

    splits = split_scenes(cfg.data, cfg.train_per_family, cfg.val_per_family)
    families = list(cfg.families or store_families(splits["train"]))
    training_view(cfg.data, splits["train"], cfg.root / "train_store")  # once, before the workers race to it
    tasks = plan(cfg, families)
    _append_start(cfg, command)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    started = time.perf_counter()
    done: set[str] = set()
    failed: dict[str, str] = {}
    pending = list(tasks)
    running: dict[cf.Future, Task] = {}
    context = multiprocessing.get_context("spawn")
    report, last_report = write_report(cfg, families, command), time.perf_counter()
    with cf.ProcessPoolExecutor(max_workers=cfg.workers, mp_context=context) as pool:
        while pending or running:
            late = stop_after is not None and time.perf_counter() - started > stop_after
            while not late and len(running) < cfg.workers:
                ready = next((t for t in pending if t.needs is None or t.needs in done), None)
                if ready is None:
                    break
                pending.remove(ready)
                running[pool.submit(run_task, cfg, ready)] = ready
            if not running:
                break  # everything left waits on a failed or unstarted training
            finished, _ = cf.wait(running, return_when=cf.FIRST_COMPLETED)
            for future in finished:
                task = running.pop(future)
                try:
                    result = future.result()
                except Exception as err:  # one failed task must not stop the others
                    failed[task.name] = f"{type(err).__name__}: {err}"
                    pending = [t for t in pending if t.needs != task.name]
                    print(f"study: FAILED {task.name}: {failed[task.name]}", file=sys.stderr, flush=True)
                    continue
                done.add(task.name)
                if result["worked"]:
                    _append_timing(cfg, result)
                if progress:
                    print(f"study: {len(done)}/{len(tasks)} {task.name} ({result['seconds']:.0f} s)", flush=True)
                if result["worked"] and time.perf_counter() - last_report > REPORT_EVERY:
                    report, last_report = write_report(cfg, families, command), time.perf_counter()
    report = write_report(cfg, families, command)
    if failed:
        report["failed"] = failed
    return report


def discordant_seeds(cfg: StudyConfig, families: Sequence[str], count: int) -> list[dict[str, Any]]:
    """Up to `count` test episodes (first main training seed) where exactly one of GameAD and the baseline collides,
    taken round-robin over families and over which of the two collided, in seed order."""
    seed = cfg.main_seeds[0]
    pools: list[list[dict[str, Any]]] = []
    for family in families:
        mine, base = (episodes_of(cfg, Task("closed_loop", v, seed, "test", family, cfg.main_episodes, cfg.test_seed))
                      for v in ("gamead", BASELINE))  # fmt: skip
        common = sorted(set(mine) & set(base))
        collided = {k: (_score(mine[k], "collision") == 1.0, _score(base[k], "collision") == 1.0) for k in common}
        pools.append([{"family": family, "seed": k[1], "collided": "gamead"} for k in common
                      if collided[k] == (True, False)])  # fmt: skip
        pools.append([{"family": family, "seed": k[1], "collided": BASELINE} for k in common
                      if collided[k] == (False, True)])  # fmt: skip
    picked: list[dict[str, Any]] = []
    while len(picked) < count and any(pools):
        for pool in pools:
            if pool and len(picked) < count:
                picked.append(pool.pop(0))
    return picked


def make_replays(cfg: StudyConfig, families: Sequence[str], count: int) -> list[dict[str, Any]]:
    """Side-by-side replays (gamead.sim.replay) of discordant test episodes into RESULTS/study_replays/; an existing
    GIF is kept. Returns what was written, also listed in RESULTS/study_replays/index.json for the report."""
    from gamead.checkpoint import CHECKPOINT
    from gamead.sim.replay import replay

    seed = cfg.main_seeds[0]
    folder = Path(cfg.results) / REPLAYS
    done = []
    overrides = {} if cfg.episode_keyframes is None else {"episode_keyframes": cfg.episode_keyframes}
    for item in discordant_seeds(cfg, families, count):
        gif = folder / f"{item['family']}_{item['seed']}.gif"
        if not gif.is_file():
            ckpts = [str(run_dir(cfg, v, seed) / CHECKPOINT) for v in ("gamead", BASELINE)]
            replay(ckpts, item["family"], item["seed"], gif, ego=cfg.ego, names=["GameAD", "SparseDrive"],
                   world_overrides=overrides)  # fmt: skip
        done.append({**item, "file": f"{REPLAYS}/{gif.name}"})
    write_json(done, folder / "index.json")
    return done


REPLAYS = "study_replays"


def _append_start(cfg: StudyConfig, command: str) -> None:
    """Log each start of the study (commit, command, time) to OUT/starts.jsonl: a resumed study names every commit
    whose code ran part of it."""
    path = cfg.root / "starts.jsonl"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as handle:
        record = {"commit": _commit(), "command": command, "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
        handle.write(json.dumps(record) + "\n")


REPORT_EVERY = 120.0
"""Seconds between report rewrites while tasks finish (the report reads every result; it is rewritten at the end)."""


def _append_timing(cfg: StudyConfig, result: Mapping[str, Any]) -> None:
    path = cfg.root / "timings.jsonl"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as handle:
        handle.write(json.dumps({**result, "finished": time.strftime("%Y-%m-%dT%H:%M:%S")}) + "\n")
        handle.flush()
        os.fsync(handle.fileno())


# --- statistics -----------------------------------------------------------------------------------------------------


CLOSED_SCORES: tuple[tuple[str, str, float], ...] = (
    ("collision", "col %", 100.0),
    ("driving_score", "DS", 1.0),
    ("route_completion", "RC %", 1.0),
    ("success", "SR %", 100.0),
    ("pre", "PRE %", 1.0),
)
"""(episode key, label, scale) of the closed-loop columns."""


def _score(record: Mapping[str, Any], key: str) -> float:
    """A closed-loop record's score; a failed episode counts 0 in DS, RC and SR, as no collision, and has no PRE."""
    if record.get("status") != "ok":
        return 0.0 if key in ("driving_score", "route_completion", "success", "collision") else math.nan
    value = record.get(key)
    return math.nan if value is None else float(value)


def episodes_of(cfg: StudyConfig, task: Task) -> dict[tuple[str, int], dict[str, Any]]:
    """{(family, episode seed): last record} of a closed-loop task's episodes that are in its seed range."""
    from gamead.sim.closed_loop import finished_episodes

    run = closed_loop_config(cfg, task)
    if not Path(run.identity_file).is_file():
        return {}
    wanted = range(task.first_seed, task.first_seed + task.episodes)
    return {(task.family, s): r for s, r in finished_episodes(run).items() if s in wanted}


def compare(
    cfg: StudyConfig, variant: str, families: Sequence[str], split: str, episodes: int, first_seed: int,
    rescore: bool = True, seeds: Sequence[int] | None = None,
) -> dict[str, Any]:  # fmt: skip
    """Closed-loop scores of `variant` and its paired difference to the baseline (same training seed, family and
    episode seed; rescoring as given for both), over the training seeds that both have episodes for."""
    seeds = list(seeds if seeds is not None else cfg.seeds_of(variant))
    mine: dict[int, dict] = {}
    base: dict[int, dict] = {}
    for s in seeds:
        mine[s], base[s] = {}, {}
        for f in families:
            mine[s].update(episodes_of(cfg, Task("closed_loop", variant, s, split, f, episodes, first_seed, rescore)))
            base[s].update(episodes_of(cfg, Task("closed_loop", BASELINE, s, split, f, episodes, first_seed, rescore)))
    row: dict[str, Any] = {"variant": variant, "seeds": [s for s in seeds if mine[s]], "scores": {}, "diff": {}}
    row["episodes"] = sum(len(m) for m in mine.values())
    for key, _, scale in CLOSED_SCORES:
        values = [scale * _score(r, key) for m in mine.values() for r in m.values()]
        finite = [v for v in values if math.isfinite(v)]
        row["scores"][key] = float(np.mean(finite)) if finite else math.nan
        if variant == BASELINE:
            continue
        diffs = {}
        for s in seeds:
            common = sorted(set(mine[s]) & set(base[s]))
            d = np.asarray([scale * (_score(mine[s][k], key) - _score(base[s][k], key)) for k in common])
            diffs[s] = d[np.isfinite(d)]
        mean, low, high = paired_bootstrap(diffs)
        row["diff"][key] = {
            "mean": mean,
            "ci_low": low,
            "ci_high": high,
            "pairs": int(sum(len(d) for d in diffs.values())),
        }
    if variant != BASELINE:
        pairs = [(mine[s][k], base[s][k]) for s in seeds for k in sorted(set(mine[s]) & set(base[s]))]
        b = sum(_score(m, "collision") == 1.0 and _score(o, "collision") == 0.0 for m, o in pairs)
        c = sum(_score(m, "collision") == 0.0 and _score(o, "collision") == 1.0 for m, o in pairs)
        row["mcnemar"] = {"only_variant": int(b), "only_baseline": int(c), "p": mcnemar_exact(b, c)}
        row["collided_with"] = _classes(r for m in mine.values() for r in m.values())
    return row


def _classes(records: Iterable[Mapping[str, Any]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for r in records:
        if r.get("status") == "ok" and r.get("collision"):
            name = str(r.get("collided_with") or "unknown")
            out[name] = out.get(name, 0) + 1
    return out


# --- report ---------------------------------------------------------------------------------------------------------

OPEN_COLUMNS = (("L2_avg", "L2 m"), ("col_avg", "col %"), ("PRE_avg", "PRE %"), ("TPC_aligned_avg", "TPC m"))


def open_loop_row(cfg: StudyConfig, variant: str, split: str, rescore: bool) -> dict[str, Any]:
    """Mean (and spread over training seeds) of the open-loop metrics, both conventions, from the cached results."""
    from gamead.evaluate import RESULTS_NPZ
    from gamead.metrics import planning

    per_seed: dict[str, list[float]] = {}
    seeds = []
    for s in cfg.seeds_of(variant):
        out = open_loop_dir(cfg, Task("open_loop", variant, s, split, rescore=rescore))
        if not (out / RESULTS_NPZ).is_file() or not (out / "metrics.json").is_file():
            continue
        inputs = planning.load_results(out / RESULTS_NPZ)
        seeds.append(s)
        for convention in ("cumulative", "at-step"):
            metrics = planning.evaluate_planning(inputs, convention=convention)
            for key, _ in OPEN_COLUMNS:
                per_seed.setdefault(f"{convention}:{key}", []).append(float(metrics[key]))
    return {"seeds": seeds, "mean": {k: float(np.mean(v)) for k, v in per_seed.items()},
            "std": {k: float(np.std(v)) for k, v in per_seed.items()}}  # fmt: skip


def loss_curves(cfg: StudyConfig, variant: str, seed: int) -> dict[str, list]:
    """Train loss (mean per chunk) and held-out loss (after each chunk) of one run."""
    from gamead.train import LOSS_LOG

    run = run_dir(cfg, variant, seed)
    train_curve, val_curve = [], []
    if (run / LOSS_LOG).is_file():
        losses = json.loads((run / LOSS_LOG).read_text())
        for end in range(cfg.chunk, len(losses) + 1, cfg.chunk):
            window = [r["total"] for r in losses[end - cfg.chunk : end]]
            train_curve.append([losses[end - 1]["step"], float(np.mean(window))])
    plan_l1 = []
    if (run / VAL_LOSSES).is_file():
        rows = json.loads((run / VAL_LOSSES).read_text())
        val_curve = [[r["step"], r["total"]] for r in rows]
        plan_l1 = [[r["step"], r["plan_reg"]] for r in rows if "plan_reg" in r]
    return {"train": train_curve, "val": val_curve, "val_plan_reg": plan_l1}


def choose_defaults(rows: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """The candidate with the lowest validation closed-loop collision rate among GameAD's defaults and the "choice"
    variants whose route completion is within 2 points of the defaults' (ties: lower DS loses)."""
    if "gamead" not in rows or not rows["gamead"]["episodes"]:
        return {"chosen": None, "rule": CHOICE_RULE}
    ref_rc = rows["gamead"]["scores"]["route_completion"]
    fair = {n: r for n, r in rows.items() if r["episodes"] and r["scores"]["route_completion"] >= ref_rc - 2.0}
    chosen = min(fair, key=lambda n: (fair[n]["scores"]["collision"], -fair[n]["scores"]["driving_score"]))
    return {"chosen": chosen, "rule": CHOICE_RULE}


CHOICE_RULE = ("lowest validation closed-loop collision rate among the defaults and the candidates whose route "
               "completion is at most 2 points below the defaults'; ties broken by the higher DS")  # fmt: skip


def _commit() -> str:
    """The commit of the gamead code that runs (its own checkout, which need not be the working directory's)."""
    here = str(Path(__file__).resolve().parent)
    try:
        out = subprocess.run(["git", "-C", here, "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                             check=True)  # fmt: skip
        dirty = subprocess.run(["git", "-C", here, "status", "--porcelain", "--untracked-files=no", "--", "."],
                               capture_output=True, text=True, check=True).stdout.strip()  # fmt: skip
        return out.stdout.strip() + (" (with uncommitted changes)" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def gather(cfg: StudyConfig, families: Sequence[str], command: str) -> dict[str, Any]:
    """Everything the report shows, from what is on disk now."""
    first = cfg.main_seeds[0]
    test_n = {v: (cfg.main_episodes if VARIANTS[v].group == "main" else cfg.other_episodes) for v in cfg.variants}
    closed = {}
    for v in cfg.variants:
        closed[v] = compare(cfg, v, families, "test", test_n[v], cfg.test_seed)
        closed[v]["per_family"] = {f: compare(cfg, v, [f], "test", test_n[v], cfg.test_seed) for f in families}
    norescore = {v: compare(cfg, v, families, "test", cfg.norescore_episodes, cfg.test_seed, False, [first])
                 for v in cfg.variants if VARIANTS[v].group == "main"}  # fmt: skip
    candidates = [v for v in cfg.variants if v == "gamead" or VARIANTS[v].group == "choice"]
    val_closed = {v: _val_scores(cfg, v, families) for v in candidates}
    open_loop = {f"{v}:{split}:{'on' if r else 'off'}": open_loop_row(cfg, v, split, r)
                 for v in cfg.variants for split in ("test", "val") for r in (True, False)}  # fmt: skip
    timings = []
    path = cfg.root / "timings.jsonl"
    if path.is_file():
        timings = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    splits = split_scenes(cfg.data, cfg.train_per_family, cfg.val_per_family)
    starts = []
    if (cfg.root / "starts.jsonl").is_file():
        starts = [json.loads(line) for line in (cfg.root / "starts.jsonl").read_text().splitlines() if line.strip()]
    return {
        "commit": _commit(),
        "starts": starts,
        "command": command,
        "config": dataclasses.asdict(cfg),
        "families": list(families),
        "scenes": {k: len(v) for k, v in splits.items()},
        "closed_loop": closed,
        "closed_loop_norescore": norescore,
        "validation_closed_loop": val_closed,
        "choice": choose_defaults(val_closed),
        "open_loop": open_loop,
        "curves": {f"{v}-seed{s}": loss_curves(cfg, v, s) for v in cfg.variants for s in cfg.seeds_of(v)},
        "timings": timings,
        "replays": _replay_index(cfg),
    }


def _replay_index(cfg: StudyConfig) -> list[dict[str, Any]]:
    path = Path(cfg.results) / REPLAYS / "index.json"
    return json.loads(path.read_text()) if path.is_file() else []


def _val_scores(cfg: StudyConfig, variant: str, families: Sequence[str]) -> dict[str, Any]:
    first = cfg.main_seeds[0]
    records = {}
    for f in families:
        records.update(episodes_of(cfg, Task("closed_loop", variant, first, "val", f, cfg.val_episodes, cfg.val_seed)))
    scores = {}
    for key, _, scale in CLOSED_SCORES:
        values = [scale * _score(r, key) for r in records.values()]
        finite = [v for v in values if math.isfinite(v)]
        scores[key] = float(np.mean(finite)) if finite else math.nan
    return {"episodes": len(records), "scores": scores}


def write_report(cfg: StudyConfig, families: Sequence[str], command: str) -> dict[str, Any]:
    """Write results/study.json, results/study.md and the curves picture from what is on disk; returns the data."""
    data = gather(cfg, families, command)
    results = Path(cfg.results)
    write_json(data, results / "study.json")
    curves = _plot_curves(data["curves"], results / "study_curves.png")
    with atomic_open(results / "study.md", "w") as handle:
        handle.write(markdown(data, cfg, curves))
    return data


def _f(value: float | None, digits: int = 1) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def _diff_cell(diff: Mapping[str, Any] | None, digits: int = 1) -> str:
    if not diff or not diff.get("pairs"):
        return "-"
    return f"{_f(diff['mean'], digits)} [{_f(diff['ci_low'], digits)}, {_f(diff['ci_high'], digits)}]"


def _mc_cell(mc: Mapping[str, Any] | None) -> str:
    return f"{mc['only_variant']} / {mc['only_baseline']}, {mc['p']:.3g}" if mc else "-"


def markdown(data: Mapping[str, Any], cfg: StudyConfig, curves: Path | None) -> str:
    closed = data["closed_loop"]
    lines = [
        "# GameAD against its SparseDrive baseline: the paired study (issue 12)",
        "",
        f"Report written at commit `{data['commit']}`; command `{data['command'] or '(library call)'}`. The study's "
        "runs so far (each resumes the last): "
        + ("; ".join(f"{s['started']} at `{s['commit']}`" for s in data["starts"]) or "none")
        + ".",
        f"Data `{cfg.data}`: families {', '.join(data['families'])}; {data['scenes']['train']} training, "
        f"{data['scenes']['val']} validation and {data['scenes']['test']} test scenes (split by scene index within "
        f"each family: the first {cfg.train_per_family} train, the next {cfg.val_per_family} validate). Preset "
        f"`{cfg.preset}`, {cfg.steps} steps, batch {cfg.batch_size}; main training seeds {list(cfg.main_seeds)}, "
        f"other variants at seeds {list(cfg.other_seeds)}. Closed loop: PID ego ({cfg.ego}), test episode seeds from "
        f"{cfg.test_seed} ({cfg.main_episodes} per family for GameAD and the baseline, {cfg.other_episodes} for the "
        f"others), validation episode seeds from {cfg.val_seed} ({cfg.val_episodes} per family).",
        "",
        "Every difference is the variant minus the baseline on the same training seed, family and episode seed, with a "
        "bootstrap 95 % CI over training seeds and, within them, episodes. McNemar: exact two-sided test on the "
        "collision outcome of the paired episodes (b = only the variant collides, c = only the baseline). A failed "
        "episode counts 0 in DS, RC and SR. Lower is better for col and PRE, higher for DS, RC and SR.",
        "",
        "## Closed loop, test seeds (rescoring on)",
        "",
        "| variant | seeds | episodes | col % | DS | RC % | SR % | PRE % | Δcol [95 % CI] | ΔDS [95 % CI] "
        "| ΔRC [95 % CI] | McNemar b / c, p | collided with |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, row in closed.items():
        s, d = row["scores"], row["diff"]
        mc_cell = _mc_cell(row.get("mcnemar"))
        classes = ", ".join(f"{k} {v}" for k, v in sorted(row.get("collided_with", {}).items())) or "-"
        lines.append(
            f"| {name} | {row['seeds']} | {row['episodes']} | {_f(s['collision'])} | {_f(s['driving_score'])} | "
            f"{_f(s['route_completion'])} | {_f(s['success'])} | {_f(s['pre'], 2)} | {_diff_cell(d.get('collision'))} "
            f"| {_diff_cell(d.get('driving_score'))} | {_diff_cell(d.get('route_completion'))} | {mc_cell} | "
            f"{classes} |"
        )
    lines += ["", "### Per family (GameAD minus baseline, Δcol [95 % CI]; col % of each)", "",
              "| family | episodes | GameAD col % | baseline col % | Δcol | ΔRC | McNemar b / c, p |",
              "|---|---|---|---|---|---|---|"]  # fmt: skip
    if "gamead" in closed:
        for fam, row in closed["gamead"]["per_family"].items():
            base = closed[BASELINE]["per_family"][fam]["scores"]
            cells = [fam, str(row["episodes"]), _f(row["scores"]["collision"]), _f(base["collision"]),
                     _diff_cell(row["diff"].get("collision")), _diff_cell(row["diff"].get("route_completion")),
                     _mc_cell(row.get("mcnemar"))]  # fmt: skip
            lines.append("| " + " | ".join(cells) + " |")
    lines += ["", f"## Closed loop with rescoring off (training seed {cfg.main_seeds[0]}, "
              f"{cfg.norescore_episodes} test episodes per family)", "",
              "| variant | episodes | col % | DS | RC % | SR % | Δcol [95 % CI] | McNemar b / c, p |",
              "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for name, row in data["closed_loop_norescore"].items():
        s, mc_cell = row["scores"], _mc_cell(row.get("mcnemar"))
        lines.append(f"| {name} | {row['episodes']} | {_f(s['collision'])} | {_f(s['driving_score'])} | "
                     f"{_f(s['route_completion'])} | {_f(s['success'])} | {_diff_cell(row['diff'].get('collision'))} | "
                     f"{mc_cell} |")  # fmt: skip
    lines += ["", "## Open loop, test scenes", "",
              "Mean over training seeds (± std over seeds). Cumulative convention (SparseDrive) and at-step; GT "
              "command.", "", "| variant | rescoring | seeds | "
              + " | ".join(f"{label} (cum.)" for _, label in OPEN_COLUMNS) + " | "
              + " | ".join(f"{label} (at-step)" for _, label in OPEN_COLUMNS) + " |",
              "|---|---|---|" + "---|" * (2 * len(OPEN_COLUMNS))]  # fmt: skip
    for name in cfg.variants:
        for flag in ("on", "off"):
            row = data["open_loop"][f"{name}:test:{flag}"]
            if not row["seeds"]:
                continue
            cells = []
            for conv in ("cumulative", "at-step"):
                for key, _ in OPEN_COLUMNS:
                    k = f"{conv}:{key}"
                    spread = f" ± {_f(row['std'][k], 2)}" if len(row["seeds"]) > 1 else ""
                    cells.append(_f(row["mean"][k], 3) + ("" if not math.isfinite(row["mean"][k]) else spread))
            lines.append(f"| {name} | {flag} | {row['seeds']} | " + " | ".join(cells) + " |")
    lines += ["", "## Choosing the defaults (validation scenes and seeds only)", "",
              f"Rule: {data['choice']['rule']}. Chosen: **{data['choice']['chosen'] or 'not yet (no episodes)'}**.", "",
              "| candidate | what | val episodes | col % | DS | RC % | val L2 m (cum.) | val col % (cum.) |",
              "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for name, row in data["validation_closed_loop"].items():
        ol = data["open_loop"].get(f"{name}:val:on", {"mean": {}})["mean"]
        s = row["scores"]
        lines.append(f"| {name} | {VARIANTS[name].about} | {row['episodes']} | {_f(s['collision'])} | "
                     f"{_f(s['driving_score'])} | {_f(s['route_completion'])} | {_f(ol.get('cumulative:L2_avg'), 3)} | "
                     f"{_f(ol.get('cumulative:col_avg'), 3)} |")  # fmt: skip
    if data["replays"]:
        lines += [
            "",
            "## Replays of discordant episodes",
            "",
            f"Test episodes (training seed {cfg.main_seeds[0]}) where exactly one of the two collides; each GIF "
            "shows both drives side by side (BEV, chosen and other plans, attention on agents, MRSA risk).",
            "",
        ]
        lines += [f"- [{r['family']} seed {r['seed']}: only {r['collided']} collides]({r['file']})"
                  for r in data["replays"]]  # fmt: skip
    lines += ["", "## Training", ""]
    if curves is not None:
        lines += [f"![train and held-out loss]({curves.name})", ""]
    lines += ["The total loss holds each variant's own terms (GameAD adds SPA's anchor loss), so compare totals "
              "within a variant; the plan L1 (`plan_reg`, winner-takes-all on the GT command's modes) is the same "
              "term for all.", "",
              "| run | final train loss (last chunk) | held-out loss: first → last (steps) | held-out plan L1: first "
              "→ last |", "|---|---|---|---|"]  # fmt: skip
    for run, curve in data["curves"].items():
        if not curve["train"] and not curve["val"]:
            continue
        tr = _f(curve["train"][-1][1], 3) if curve["train"] else "-"
        val = curve["val"]
        vl = f"{val[0][1]:.3f} → {val[-1][1]:.3f} ({val[0][0]}..{val[-1][0]})" if val else "-"
        pl = curve.get("val_plan_reg") or []
        l1 = f"{pl[0][1]:.3f} → {pl[-1][1]:.3f}" if pl else "-"
        lines.append(f"| {run} | {tr} | {vl} | {l1} |")
    lines += ["", "## Wall time of each part (2 cores, `workers` processes of one thread each)", ""]
    by_kind: dict[str, float] = {}
    for t in data["timings"]:
        kind = t["task"].split(" ")[0]
        by_kind[kind] = by_kind.get(kind, 0.0) + t["seconds"]
    lines += [f"- {kind}: {sec / 60:.1f} min of worker time" for kind, sec in by_kind.items()] or ["- nothing yet"]
    lines += ["", f"Raw data: `study.json`; episodes and models under `{cfg.out}`.", ""]
    return "\n".join(lines)


def _plot_curves(curves: Mapping[str, Mapping[str, list]], path: Path) -> Path | None:
    """Train (per-chunk mean) and held-out loss of every run, one panel per variant."""
    runs = {k: v for k, v in curves.items() if v["train"] or v["val"]}
    if not runs:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    variants = list(dict.fromkeys(k.rsplit("-seed", 1)[0] for k in runs))
    cols = min(4, len(variants))
    rows = math.ceil(len(variants) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3 * rows), squeeze=False, sharey=True)
    for ax, variant in zip(axes.flat, variants, strict=False):
        for run, curve in runs.items():
            if run.rsplit("-seed", 1)[0] != variant:
                continue
            seed = run.rsplit("-seed", 1)[1]
            if curve["train"]:
                x, y = zip(*curve["train"], strict=True)
                ax.plot(x, y, "-", label=f"train s{seed}")
            if curve["val"]:
                x, y = zip(*curve["val"], strict=True)
                ax.plot(x, y, "o--", label=f"held-out s{seed}")
        ax.set_title(variant)
        ax.set_xlabel("step")
        ax.legend(fontsize=6)
    for ax in list(axes.flat)[len(variants) :]:
        ax.axis("off")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=80)
    plt.close(fig)
    os.replace(tmp, path)
    return path
