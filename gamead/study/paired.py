"""Paired closed-loop statistics of the study: a variant against the baseline on the same training seed, family and
episode seed."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gamead.metrics.closed_loop import mcnemar_exact, paired_bootstrap, paired_score
from gamead.study.plan import BASELINE, StudyConfig, Task, closed_loop_config

# --- statistics -----------------------------------------------------------------------------------------------------


CLOSED_SCORES: tuple[tuple[str, str, float], ...] = (
    ("collision", "col %", 100.0),
    ("driving_score", "DS", 1.0),
    ("route_completion", "RC %", 1.0),
    ("success", "SR %", 100.0),
    ("pre", "PRE %", 1.0),
)
"""(episode key, label, scale) of the closed-loop columns."""


episode_score = paired_score
"""The study's name for metrics.closed_loop.paired_score."""


def episodes_of(cfg: StudyConfig, task: Task) -> dict[tuple[str, int], dict[str, Any]]:
    """{(family, episode seed): last record} of a closed-loop task's episodes that are in its seed range and were
    driven by this very run (their run key is the one the model's checkpoint, the world and the code make now): the
    episodes of a model retrained in place, or of other code, are not reported as this model's."""
    from gamead.sim.closed_loop import finished_episodes, run_identity, run_key

    run = closed_loop_config(cfg, task)
    if not Path(run.identity_file).is_file() or not Path(run.planner).is_file():
        return {}
    key = run_key(run_identity(run))
    wanted = range(task.first_seed, task.first_seed + task.episodes)
    return {(task.family, s): r for s, r in finished_episodes(run).items() if s in wanted and r.get("run_key") == key}


def compare(
    cfg: StudyConfig, variant: str, families: Sequence[str], split: str, episodes: int, first_seed: int,
    rescore: bool = True, seeds: Sequence[int] | None = None, reference: str = BASELINE,
) -> dict[str, Any]:  # fmt: skip
    """Closed-loop scores of `variant` and its paired difference to `reference` (the baseline by default; same
    training seed, family and episode seed; rescoring as given for both), over the training seeds both have."""
    seeds = list(seeds if seeds is not None else cfg.seeds_of(variant))
    mine: dict[int, dict] = {}
    base: dict[int, dict] = {}
    for s in seeds:
        mine[s], base[s] = {}, {}
        for f in families:
            mine[s].update(episodes_of(cfg, Task("closed_loop", variant, s, split, f, episodes, first_seed, rescore)))
            base[s].update(episodes_of(cfg, Task("closed_loop", reference, s, split, f, episodes, first_seed, rescore)))
    row: dict[str, Any] = {"variant": variant, "seeds": [s for s in seeds if mine[s]], "scores": {}, "diff": {}}
    row["episodes"] = sum(len(m) for m in mine.values())
    for key, _, scale in CLOSED_SCORES:
        values = [scale * episode_score(r, key) for m in mine.values() for r in m.values()]
        finite = [v for v in values if math.isfinite(v)]
        row["scores"][key] = float(np.mean(finite)) if finite else math.nan
        if variant == reference:
            continue
        diffs = {}
        for s in seeds:
            common = sorted(set(mine[s]) & set(base[s]))
            d = np.asarray([scale * (episode_score(mine[s][k], key) - episode_score(base[s][k], key)) for k in common])
            diffs[s] = d[np.isfinite(d)]
        mean, low, high = paired_bootstrap(diffs)
        row["diff"][key] = {
            "mean": mean,
            "ci_low": low,
            "ci_high": high,
            "pairs": int(sum(len(d) for d in diffs.values())),
        }
    if variant != reference:
        pairs = [(mine[s][k], base[s][k]) for s in seeds for k in sorted(set(mine[s]) & set(base[s]))]
        b = sum(episode_score(m, "collision") == 1.0 and episode_score(o, "collision") == 0.0 for m, o in pairs)
        c = sum(episode_score(m, "collision") == 0.0 and episode_score(o, "collision") == 1.0 for m, o in pairs)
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
