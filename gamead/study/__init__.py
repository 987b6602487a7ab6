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

Modules: `plan` (variants, StudyConfig, the scene split, the tasks and their order), `tasks` (what a worker runs),
`runner` (the scheduler), `paired` (the paired statistics on episodes), `report` (study.md, study.json, the curves),
`replays` (side-by-side GIFs of discordant episodes).
"""

from gamead.study.paired import CLOSED_KEYS, compare, episodes_of
from gamead.study.plan import (
    BASELINE,
    STAGES,
    VARIANTS,
    StudyConfig,
    Task,
    Variant,
    check_split,
    check_study_models,
    closed_loop_config,
    open_loop_dir,
    plan,
    run_dir,
    split_scenes,
    store_families,
    training_view,
    variant_config,
)
from gamead.study.replays import REPLAYS, discordant_seeds, make_replays
from gamead.study.report import choose_defaults, gather, markdown, write_report
from gamead.study.runner import run_study
from gamead.study.tasks import run_task

__all__ = [
    "BASELINE",
    "CLOSED_KEYS",
    "REPLAYS",
    "STAGES",
    "VARIANTS",
    "StudyConfig",
    "Task",
    "Variant",
    "check_split",
    "check_study_models",
    "choose_defaults",
    "closed_loop_config",
    "compare",
    "discordant_seeds",
    "episodes_of",
    "gather",
    "make_replays",
    "markdown",
    "open_loop_dir",
    "plan",
    "run_dir",
    "run_study",
    "run_task",
    "split_scenes",
    "store_families",
    "training_view",
    "variant_config",
    "write_report",
]
