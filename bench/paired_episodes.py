"""Paired closed-loop comparisons of episode files: B minus A on the same (family, episode seed).

For probes whose episodes live outside a study (bench/inference_probe.py runs, one directory per model): each
`--pair NAME A B` names two sets of episode JSONL files (globs, comma-separated); the episodes are keyed by the
record's family and seed, the last record of a seed in a file counts (a retry replaces its failed attempt), and only
keys present in both sets are compared. Per pair: the collision rate, DS and RC of each side, the mean difference
B - A with a bootstrap 95 % CI over the paired episodes, and the exact McNemar test on collisions (b = only B
collides, c = only A). A file holding records of more than one run key, or two files holding the same episode, is
refused (the episodes would mix runs).

    .venv/bin/python bench/paired_episodes.py \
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
from report_io import write_results

from gamead.metrics.closed_loop import mcnemar_exact, paired_bootstrap, paired_score

SCORES = (("collision", "col %", 100.0), ("driving_score", "DS", 1.0), ("route_completion", "RC %", 1.0))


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


def compare(a: dict, b: dict) -> dict[str, Any]:
    """B minus A over their common keys: means of each side, paired differences with CIs, McNemar."""
    common = sorted(set(a) & set(b))
    row: dict[str, Any] = {"pairs": len(common), "families": sorted({k[0] for k in common})}
    for key, _, scale in SCORES:
        va = np.asarray([scale * paired_score(a[k], key) for k in common])
        vb = np.asarray([scale * paired_score(b[k], key) for k in common])
        mean, low, high = paired_bootstrap({0: vb - va})
        means = [float(v.mean()) if common else float("nan") for v in (va, vb)]
        row[key] = {"a": means[0], "b": means[1], "diff": mean, "ci_low": low, "ci_high": high}
    only_b = sum(paired_score(b[k], "collision") > paired_score(a[k], "collision") for k in common)
    only_a = sum(paired_score(b[k], "collision") < paired_score(a[k], "collision") for k in common)
    row["mcnemar"] = {"only_b": int(only_b), "only_a": int(only_a), "p": mcnemar_exact(int(only_b), int(only_a))}
    return row


def main(argv: list[str] | None = None) -> int:
    from gamead.study.report import code_commit

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pair", nargs=3, action="append", required=True, metavar=("NAME", "A", "B"))
    parser.add_argument("--out", required=True, help="writes OUT.json and OUT.md")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    try:
        rows = {name: compare(load(a), load(b)) for name, a, b in args.pair}
    except BadInput as err:
        print(f"paired_episodes.py: error: --pair: {err}", file=sys.stderr)
        return 2
    result = {"pairs": {name: {"a": a, "b": b} for name, a, b in args.pair}, "rows": rows,
              "command": "python " + " ".join(sys.argv), "commit": code_commit(),
              "seconds": time.perf_counter() - start}  # fmt: skip
    out = Path(args.out)
    lines = ["# Paired closed-loop comparisons (B − A on the same family and episode seed)", "",
             f"Commit `{result['commit']}`; command: `{result['command']}`. Bootstrap 95 % CI over the paired "
             "episodes; McNemar: exact two-sided, b = only B collides, c = only A.", "",
             "| comparison | pairs | col % A → B | Δcol [95 % CI] | DS A → B | ΔDS [95 % CI] | RC % A → B | "
             "ΔRC [95 % CI] | McNemar b / c, p |", "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for name, row in rows.items():
        cells = [name, str(row["pairs"])]
        for key, _, _ in SCORES:
            r = row[key]
            cells += [f"{r['a']:.1f} → {r['b']:.1f}", f"{r['diff']:+.1f} [{r['ci_low']:+.1f}, {r['ci_high']:+.1f}]"]
        mc = row["mcnemar"]
        cells.append(f"{mc['only_b']} / {mc['only_a']}, {mc['p']:.3g}")
        lines.append("| " + " | ".join(cells) + " |")
    write_results(out, result, lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
