"""Paired closed-loop statistics of the study: a variant against the baseline on the same training seed, family and
episode seed."""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from gamead.metrics.paired import mean_scores, paired_difference
from gamead.study.plan import BASELINE, StudyConfig, Task, closed_loop_config

CLOSED_KEYS: tuple[str, ...] = ("collision", "driving_score", "route_completion", "success", "pre")
"""The closed-loop scores of the study's report (keys of gamead.metrics.closed_loop.SCORES)."""


def episodes_of(cfg: StudyConfig, task: Task) -> dict[tuple[str, int], Mapping[str, Any]]:
    """{(family, episode seed): last record} of a closed-loop task's episodes that are in its seed range and were
    driven by this very run (their run key is the one the model's checkpoint, the world and the code make now): the
    episodes of a model retrained in place, or of other code, are not reported as this model's."""
    from gamead.sim.closed_loop import finished_episodes, run_identity, run_key

    run = closed_loop_config(cfg, task)
    if not Path(run.identity_file).is_file() or not Path(run.planner).is_file():
        return {}
    key = run_key(run_identity(run))
    wanted = range(task.first_seed, task.first_seed + task.episodes)
    return {(task.family, s): r for s, r in finished_episodes(run).items() if s in wanted and r.run_key == key}


def compare(
    cfg: StudyConfig, variant: str, families: Sequence[str], split: str, episodes: int, first_seed: int,
    rescore: bool = True, seeds: Sequence[int] | None = None, reference: str = BASELINE,
) -> dict[str, Any]:  # fmt: skip
    """Closed-loop scores of `variant` and its paired difference to `reference` (the baseline by default; same
    training seed, family and episode seed; rescoring as given for both), over the training seeds both have:
    gamead.metrics.paired.paired_difference with the reference as A and the variant as B (McNemar's `only_b`: only
    the variant collides)."""
    seeds = list(seeds if seeds is not None else cfg.seeds_of(variant))
    mine: dict[int, dict] = {}
    base: dict[int, dict] = {}
    for s in seeds:
        mine[s], base[s] = {}, {}
        for f in families:
            mine[s].update(episodes_of(cfg, Task("closed_loop", variant, s, split, f, episodes, first_seed, rescore)))
            base[s].update(episodes_of(cfg, Task("closed_loop", reference, s, split, f, episodes, first_seed, rescore)))
    row: dict[str, Any] = {"variant": variant, "seeds": [s for s in seeds if mine[s]]}
    row["episodes"] = sum(len(m) for m in mine.values())
    row["scores"] = mean_scores((r for m in mine.values() for r in m.values()), CLOSED_KEYS)
    row["diff"] = {}
    if variant != reference:
        paired = paired_difference({s: (base[s], mine[s]) for s in seeds}, CLOSED_KEYS)
        row["diff"] = {key: {k: d[k] for k in ("mean", "ci_low", "ci_high", "pairs")}
                       for key, d in paired["scores"].items()}  # fmt: skip
        row["mcnemar"] = paired["mcnemar"]
        row["collided_with"] = _classes(r for m in mine.values() for r in m.values())
    return row


def _classes(records: Iterable[Mapping[str, Any]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for r in records:
        if r.get("status") == "ok" and r.get("collision"):
            name = str(r.get("collided_with") or "unknown")
            out[name] = out.get(name, 0) + 1
    return out
