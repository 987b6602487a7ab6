"""The study's plan: its variants, its configuration, the scene split, and the tasks in the order they run."""

from __future__ import annotations

import dataclasses
import json
import os
import re
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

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
        Variant("cv_motion", (("modules__mrsa__cv_motion", True),), "choice",
                "MRSA layer 0's risk from each agent's constant-velocity roll-out"),
        Variant("top_m_8", (("modules__mrsa__top_m", 8),), "choice",
                "MRSA keeps 8 agents per mode (the default before the crowded-world study chose 32)"),
        Variant("rces_consistency", (("modules__rces__consistency_weight", 1.0),
                                     ("modules__rces__consistency_scale", "logit_spread")), "choice",
                "RCES consistency term on, scaled to the logits' spread"),
    )
}  # fmt: skip
"""Every variant the study knows; GameAD's defaults are the preset's (M = 32, beta 2, per-mode normalisation, no RCES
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
        require_integers(self, "study", ("steps", "chunk", "batch_size", "train_per_family", "val_per_family",
                                         "workers"), minimum=1)  # fmt: skip
        require_integers(self, "study", ("main_episodes", "other_episodes", "norescore_episodes", "val_episodes",
                                         "test_seed", "val_seed"), minimum=0)  # fmt: skip
        if self.episode_keyframes is not None:  # refused here, not after both models have trained
            require_integers(self, "study", ("episode_keyframes",), minimum=1)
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


def require_integers(cfg: Any, scope: str, names: Sequence[str], minimum: int) -> None:
    """Each field in `names` of `cfg` must be an integer (not a bool) >= minimum; the error names the field and its
    flag (`study.steps (--steps)`)."""
    for name in names:
        value = getattr(cfg, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            raise ValueError(f"{scope}.{name} (--{name.replace('_', '-')}): expected an integer >= {minimum}, "
                             f"got {value!r}")  # fmt: skip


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


def check_split(cfg: Any, record: bool = False) -> dict[str, list[str]]:
    """The split of a study's --out (a StudyConfig or CameraStudyConfig `cfg`), refused where OUT/split.json says
    its models and results came from another one: another --train-per-family / --val-per-family /
    --episode-keyframes, or a store whose scenes changed; every number would be read under the new labels.
    `record`: write split.json when absent (a run; --report-only only checks)."""
    from gamead.errors import RunMismatch
    from gamead.io import write_json

    splits = split_scenes(cfg.data, cfg.train_per_family, cfg.val_per_family)
    flags = {"train_per_family": cfg.train_per_family, "val_per_family": cfg.val_per_family,
             "episode_keyframes": cfg.episode_keyframes}  # fmt: skip
    path = cfg.root / "split.json"
    saved = json.loads(path.read_text()) if path.is_file() else None
    if saved is None:
        if record:
            path.parent.mkdir(parents=True, exist_ok=True)
            write_json({**flags, "scenes": splits}, path)
        return splits
    for key, value in flags.items():
        if saved.get(key) != value:
            flag = "--" + key.replace("_", "-")
            raise RunMismatch(f"--out {cfg.root}: its models and results were made with {flag} {saved.get(key)}, "
                              f"not {value} ({path}); use another --out, or {flag} {saved.get(key)}")  # fmt: skip
    for name, ids in splits.items():
        if saved.get("scenes", {}).get(name) != ids:
            raise RunMismatch(f"--out {cfg.root}: the {name} scenes of --data {cfg.data} are not those its models and "
                              f"results were made with ({path} lists {len(saved.get('scenes', {}).get(name) or [])}, "
                              f"the store gives {len(ids)}); use another --out")  # fmt: skip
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
        if link.is_symlink() and Path(os.readlink(link)).resolve() != (src / scene).resolve():
            raise ValueError(f"{view}: scene {scene} links to {os.readlink(link)}, not to --data {data}; this run "
                             "directory was made from another store (use another --out)")  # fmt: skip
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


def check_study_models(cfg: StudyConfig) -> None:
    """Refuse an --out whose trained models (models/<variant>-seed<s>/config.json) were trained with another config
    than this study's options make (another --preset, --steps, --batch-size): their numbers would be reported under
    the new options. RunMismatch names the model and the fields that differ."""
    from gamead.config import ExperimentConfig, migrate_config
    from gamead.errors import RunMismatch
    from gamead.io import tree_differences

    for path in sorted((cfg.root / "models").glob("*-seed*/config.json")):
        variant, _, seed = path.parent.name.rpartition("-seed")
        if variant not in VARIANTS or not seed.isdigit():
            continue
        saved = ExperimentConfig.from_dict(migrate_config(json.loads(path.read_text())))
        wanted = variant_config(cfg.preset, variant, int(seed), cfg.steps, cfg.batch_size)
        differs = tree_differences(saved.to_dict(), wanted.to_dict())
        if differs:
            raise RunMismatch(f"--out {cfg.root}: {path.parent.name} was trained with another config than these "
                              f"options make (differs in: {', '.join(differs[:6])}); its numbers would be reported "
                              "under them. Use another --out, or the options it was run with")  # fmt: skip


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


VAL_LOSSES = "val_losses.json"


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
