"""Paired closed-loop statistics: B minus A on the same episodes, with a bootstrap CI and the exact McNemar test.

Two planners (A, the reference, and B) drive the same episode seeds, possibly for several training seeds each. For
every score of `gamead.metrics.closed_loop.SCORES` asked for, the paired difference B - A is bootstrapped over the
training seeds and, within each drawn one, over its episodes (`paired_bootstrap`); the collision outcome of the pairs
goes to the exact two-sided McNemar test. The discordant pairs are named the same everywhere: `only_a` (only A
collides) and `only_b` (only B collides).

A failed episode (its record's status is not "ok") counts 0 in DS, RC and success and as no collision, and has no
other score (`paired_score`), so that a pair is never dropped from the headline scores for one side's crash.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from gamead.metrics.closed_loop import SCORES

Record = Mapping[str, Any]
"""One episode's JSONL record (gamead.sim.closed_loop): its status and its scores (score_episode's keys)."""

PAIRED_KEYS: tuple[str, ...] = ("collision", "driving_score", "route_completion")
"""The scores a paired comparison reports unless asked for others (keys of SCORES)."""

FAILED_COUNTS_ZERO: tuple[str, ...] = ("driving_score", "route_completion", "success", "collision")
"""Scores in which a failed episode counts as 0 in a paired comparison; it has no other score there."""

LABELS: dict[str, str] = {key: label for key, label, _ in SCORES}
SCALES: dict[str, float] = {key: scale for key, _, scale in SCORES}


def paired_score(record: Record, key: str) -> float:
    """An episode record's score `key` (unscaled): a failed episode counts 0 in FAILED_COUNTS_ZERO and NaN in the
    others; a missing value is NaN."""
    if record.get("status") != "ok":
        return 0.0 if key in FAILED_COUNTS_ZERO else math.nan
    value = record.get(key)
    return math.nan if value is None else float(value)


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value from the discordant pair counts (only A collides, only B collides):
    2 x P(X <= min) for X ~ Binomial(only_a + only_b, 1/2), capped at 1; 1.0 without discordant pairs."""
    n = only_a + only_b
    if n == 0:
        return 1.0
    k = min(only_a, only_b)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0**n
    return min(1.0, 2.0 * tail)


def paired_bootstrap(
    diffs: Mapping[Any, np.ndarray], resamples: int = 2000, seed: int = 0, level: float = 0.95
) -> tuple[float, float, float]:
    """(mean, low, high) of a paired difference, bootstrapped over training seeds and, within each drawn seed, over
    its episodes (`diffs` = {training seed: per-episode differences}). The point estimate is the mean of the seeds'
    means; one seed: the episode bootstrap alone; NaNs when no seed has a difference."""
    groups = [np.asarray(v, dtype=np.float64) for v in diffs.values() if len(v)]
    if not groups:
        return math.nan, math.nan, math.nan
    rng = np.random.default_rng(seed)
    means = np.empty(resamples)
    for r in range(resamples):
        picked = [groups[i] for i in rng.integers(0, len(groups), len(groups))]
        means[r] = np.mean([g[rng.integers(0, g.size, g.size)].mean() for g in picked])
    alpha = (1.0 - level) / 2.0
    point = float(np.mean([g.mean() for g in groups]))
    return point, float(np.quantile(means, alpha)), float(np.quantile(means, 1.0 - alpha))


def mean_scores(records: Iterable[Record], keys: Sequence[str]) -> dict[str, float]:
    """{key: mean of the finite scaled scores (SCALES) over the records}, NaN where none is finite."""
    records = list(records)
    out = {}
    for key in keys:
        finite = [v for r in records if math.isfinite(v := SCALES[key] * paired_score(r, key))]
        out[key] = float(np.mean(finite)) if finite else math.nan
    return out


def discordant(pairs: Iterable[tuple[Record, Record]]) -> dict[str, Any]:
    """The exact McNemar test on the collision outcome of (A, B) episode pairs: {"only_a", "only_b", "p"}."""
    hits = [(paired_score(a, "collision") > 0, paired_score(b, "collision") > 0) for a, b in pairs]
    only_a = sum(ha and not hb for ha, hb in hits)
    only_b = sum(hb and not ha for ha, hb in hits)
    return {"only_a": only_a, "only_b": only_b, "p": mcnemar_exact(only_a, only_b)}


def paired_difference(
    groups: Mapping[Any, tuple[Mapping[Any, Record], Mapping[Any, Record]]],
    keys: Sequence[str] = PAIRED_KEYS,
) -> dict[str, Any]:
    """B minus A on the same episodes. `groups`: {training seed: (A's episodes, B's episodes)}, each {episode key:
    record}; only the episode keys both sides have are paired.

    Returns {"pairs": paired episodes, "scores": {key: {"label", "a", "b", "mean", "ci_low", "ci_high", "pairs"}},
    "mcnemar": discordant(...)}: per score (scaled by SCALES) each side's mean over the paired episodes, the mean
    difference B - A with its bootstrap 95 % CI (paired_bootstrap, over training seeds and episodes) and how many
    pairs have a finite difference (a pair whose score is NaN on either side is left out of that score).
    """
    common = {g: sorted(set(a) & set(b)) for g, (a, b) in groups.items()}
    pairs = [(a[k], b[k]) for g, (a, b) in groups.items() for k in common[g]]
    result: dict[str, Any] = {"pairs": len(pairs), "scores": {}}
    for key in keys:
        scale = SCALES[key]
        diffs = {}
        for g, (a, b) in groups.items():
            d = np.asarray([scale * (paired_score(b[k], key) - paired_score(a[k], key)) for k in common[g]])
            diffs[g] = d[np.isfinite(d)]
        mean, low, high = paired_bootstrap(diffs)
        side_a, side_b = (mean_scores((p[i] for p in pairs), [key])[key] for i in (0, 1))
        result["scores"][key] = {"label": LABELS[key], "a": side_a, "b": side_b, "mean": mean, "ci_low": low,
                                 "ci_high": high, "pairs": int(sum(len(d) for d in diffs.values()))}  # fmt: skip
    result["mcnemar"] = discordant(pairs)
    return result
