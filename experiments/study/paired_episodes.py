"""Paired closed-loop comparisons of episode files: B minus A on the same (family, episode seed).

For probes whose episodes live outside a study (experiments/study/inference_probe.py runs, one directory per
model): each `--pair NAME A B` names two sets of episode JSONL files (globs, comma-separated); the episodes are keyed
by the record's family and seed, the last record of a seed in a file counts (a retry replaces its failed attempt),
and only keys present in both sets are compared. Per pair (gamead.metrics.paired.paired_difference): the collision
rate, DS and RC of each side, the mean difference B - A with a bootstrap 95 % CI over the paired episodes, and the
exact McNemar test on collisions (only_b: only B collides, only_a: only A). A file holding records of more than one
run key, or two files holding the same episode, is refused (the episodes would mix runs).

Training seeds: A and B may each hold several groups separated by ";" (one per training seed, in the same order on
both sides: group i of A pairs with group i of B). The difference is then bootstrapped over the groups and, within
each drawn group, over its episodes (as `gamead study` does); the side means and the McNemar
counts pool every pair.

Where route completion goes: a collision ends an episode, so a lower RC is either earlier crashes or slower driving.
Each pair falls in one of four outcomes (neither collides, only A, only B, both); per outcome the number of pairs and
its mean RC difference, whose share-weighted sum is the pooled mean RC difference over every pair. For the pairs
where neither side collides, the time-out rate and the efficiency (ego speed over the surrounding traffic's, %) of
each side, and the RC difference's CI: there RC is lost only by driving too slowly to finish.

    .venv/bin/python -m experiments.study.paired_episodes \
        --pair "GameAD, K=3 vs as trained" 'runs/probe_k/gamead/closed_loop/episodes_gamead-seed0_*_pid.jsonl' \
            'runs/probe_k/gamead/closed_loop/episodes_gamead-seed0__k3_*_pid.jsonl' \
        --out results/study_crowd/probe_k
"""

from __future__ import annotations

import argparse
import glob
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from gamead.io import write_results
from gamead.metrics.paired import PAIRED_KEYS, paired_bootstrap, paired_difference, paired_score
from gamead.study.report import pairs_table


class BadInput(ValueError):
    """A pattern that matches nothing, or a file that is not one run's episodes."""


def load(patterns: str) -> dict[tuple[str, int], dict[str, Any]]:
    """{(family, seed): the seed's last record} over the files the comma-separated globs match."""
    files = sorted({f for p in patterns.split(",") for f in glob.glob(p.strip())})
    if not files:
        raise BadInput(f"{patterns!r}: matches no episode file")
    out: dict[tuple[str, int], dict[str, Any]] = {}
    source: dict[tuple[str, int], str] = {}
    for name in files:
        keys = set()
        with open(name) as handle:
            for number, line in enumerate(handle, 1):
                if not line.strip():
                    continue
                try:
                    record = json.loads(line)
                    key = (str(record["family"]), int(record["seed"]))
                except (ValueError, KeyError, TypeError) as err:
                    raise BadInput(f"{name}:{number}: expected an episode record with family and seed ({err})") from err
                keys.add(record.get("run_key"))
                if source.setdefault(key, name) != name:
                    raise BadInput(f"{name} and {source[key]} both hold {key[0]} seed {key[1]}; expected one run per "
                                   "episode (narrow the pattern)")  # fmt: skip
                out[key] = record
        if len(keys) > 1:
            raise BadInput(f"{name}: records of {len(keys)} run keys {sorted(map(str, keys))}; expected one run")
    return out


def load_groups(patterns: str) -> list[dict[tuple[str, int], dict[str, Any]]]:
    """One `load` per ";"-separated group (a training seed each)."""
    return [load(group) for group in patterns.split(";")]


def compare(a: dict | list[dict], b: dict | list[dict]) -> dict[str, Any]:
    """B minus A over their common keys (per group when given lists of groups, one per training seed): means of each
    side, paired differences with CIs (over groups and episodes), McNemar over every pair."""
    groups_a, groups_b = (x if isinstance(x, list) else [x] for x in (a, b))
    if len(groups_a) != len(groups_b):
        raise BadInput(f"A has {len(groups_a)} training-seed groups and B {len(groups_b)}; expected as many")
    commons = [sorted(set(ga) & set(gb)) for ga, gb in zip(groups_a, groups_b, strict=True)]
    row: dict[str, Any] = {"pairs": sum(map(len, commons)), "pairs_per_group": [len(c) for c in commons],
                           "families": sorted({k[0] for c in commons for k in c})}  # fmt: skip
    paired = paired_difference(dict(enumerate(zip(groups_a, groups_b, strict=True))), PAIRED_KEYS)
    for key, d in paired["scores"].items():
        row[key] = {"a": d["a"], "b": d["b"], "diff": d["mean"], "ci_low": d["ci_low"], "ci_high": d["ci_high"]}
    row["mcnemar"] = paired["mcnemar"]
    row["rc_by_outcome"] = rc_by_outcome(groups_a, groups_b, commons)
    return row


OUTCOMES = ("neither", "only_a", "only_b", "both")
"""Pair outcomes by who collides: neither side, only A, only B, both."""


def rc_by_outcome(groups_a: list[dict], groups_b: list[dict], commons: list[list]) -> dict[str, Any]:
    """The RC difference B - A split by pair outcome (OUTCOMES): per outcome its pairs, mean difference and
    contribution (share of all pairs x mean difference; the contributions sum to `pooled_diff`, the mean over every
    pair). The "neither" outcome adds each side's time-out rate and efficiency and a CI of its difference (over
    training-seed groups and episodes)."""
    diffs: dict[str, list[list[float]]] = {o: [[] for _ in commons] for o in OUTCOMES}
    extra: dict[str, list[float]] = {f"{k}_{s}": [] for k in ("timeout", "efficiency") for s in "ab"}
    for i, (ga, gb, common) in enumerate(zip(groups_a, groups_b, commons, strict=True)):
        for key in common:
            ca, cb = (paired_score(g[key], "collision") > 0 for g in (ga, gb))
            outcome = OUTCOMES[int(ca) + 2 * int(cb)]
            rc_a, rc_b = (paired_score(g[key], "route_completion") for g in (ga, gb))
            diffs[outcome][i].append(rc_b - rc_a)
            if outcome == "neither":
                for side, g in (("a", ga), ("b", gb)):
                    extra[f"timeout_{side}"].append(100.0 * paired_score(g[key], "timeout"))
                    extra[f"efficiency_{side}"].append(paired_score(g[key], "efficiency"))
    total = sum(map(len, commons))
    out: dict[str, Any] = {"pairs": total}
    for outcome in OUTCOMES:
        flat = [d for group in diffs[outcome] for d in group]
        mean = float(np.mean(flat)) if flat else float("nan")
        share = len(flat) / total if total else float("nan")
        out[outcome] = {"pairs": len(flat), "share": share, "mean_diff": mean,
                        "contribution": share * mean if flat else 0.0}  # fmt: skip
    neither = out["neither"]
    neither["diff"], neither["ci_low"], neither["ci_high"] = paired_bootstrap(
        {i: np.asarray(g) for i, g in enumerate(diffs["neither"])}
    )
    for name, values in extra.items():
        finite = [v for v in values if np.isfinite(v)]
        neither[name] = float(np.mean(finite)) if finite else float("nan")
    out["pooled_diff"] = sum(out[o]["contribution"] for o in OUTCOMES) if total else float("nan")
    return out


def main(argv: list[str] | None = None) -> int:
    from gamead.study.report import code_commit

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pair", nargs=3, action="append", required=True, metavar=("NAME", "A", "B"))
    parser.add_argument("--out", required=True, help="writes OUT.json and OUT.md")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    try:
        rows = {name: compare(load_groups(a), load_groups(b)) for name, a, b in args.pair}
    except BadInput as err:
        print(f"paired_episodes.py: error: --pair: {err}", file=sys.stderr)
        return 2
    result = {"pairs": {name: {"a": a, "b": b} for name, a, b in args.pair}, "rows": rows,
              "command": "python " + " ".join(sys.argv), "commit": code_commit(),
              "seconds": time.perf_counter() - start}  # fmt: skip
    out = Path(args.out)
    lines = ["# Paired closed-loop comparisons (B − A on the same family and episode seed)", "",
             f"Commit `{result['commit']}`; command: `{result['command']}`. Bootstrap 95 % CI over the paired "
             "episodes (and the training seeds, where a side names several \";\"-separated groups); McNemar: exact "
             "two-sided over every pair, b = only B collides, c = only A.", "", *pairs_table(rows)]  # fmt: skip
    lines += _outcome_table(rows)
    write_results(out, result, lines)
    return 0


def _outcome_table(rows: dict[str, dict[str, Any]]) -> list[str]:
    """Markdown: where each comparison's RC difference comes from (rc_by_outcome)."""
    lines = ["", "## Where route completion goes (B − A by who collides)", "",
             "Per outcome: pairs and mean ΔRC (its contribution to the pooled ΔRC over every pair). Where neither "
             "collides, RC is lost only by not finishing in time: time-out % and efficiency (ego speed / traffic "
             "speed, %) of each side.", "",
             "| comparison | pooled ΔRC | neither collides: pairs, ΔRC [95 % CI] | time-out % A → B | "
             "efficiency A → B | only A collides: pairs, ΔRC (contr.) | only B collides: pairs, ΔRC (contr.) | "
             "both: pairs, ΔRC (contr.) |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for name, row in rows.items():
        r = row["rc_by_outcome"]
        n = r["neither"]
        cells = [
            name,
            f"{r['pooled_diff']:+.2f}",
            f"{n['pairs']}, {n['mean_diff']:+.2f} [{n['ci_low']:+.2f}, {n['ci_high']:+.2f}] "
            f"(contr. {n['contribution']:+.2f})",
            f"{n['timeout_a']:.1f} → {n['timeout_b']:.1f}",
            f"{n['efficiency_a']:.1f} → {n['efficiency_b']:.1f}",
        ]
        cells += [f"{r[o]['pairs']}, {r[o]['mean_diff']:+.2f} ({r[o]['contribution']:+.2f})"
                  for o in ("only_a", "only_b", "both")]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    return lines


if __name__ == "__main__":
    sys.exit(main())
