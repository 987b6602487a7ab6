"""The GameAD study on one page: every part's paired comparisons, the validation choice and the open loop.

The study runs in parts, each with its own report (results/study.md for the three-seed GameAD / baseline pair,
results/study_ablations/ for the ablations and rescoring off, results/study_choice/ for the beta sweep), and the
paired comparisons of each part live in the JSON that experiments/study/paired_episodes.py wrote. This script reads
those files (nothing is recomputed; every number is the source's) and writes one page: a table per `--pairs` file,
the candidates and the choice of each `--study` report that drove validation seeds, and the open-loop test rows of
every variant (rescoring on and off), each row naming the file it came from and each source its commit and command.

    .venv/bin/python -m experiments.study.study_summary --out results/study_summary \\
        --pairs "GameAD against the baseline, three training seeds" results/study_seeds.json \\
        --pairs "Modules removed and rescoring off, seed 0" results/study_ablations/pairs.json \\
        --study results/study.json --study results/study_ablations/study.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from gamead.io import checkout_commit, write_results
from gamead.study.report import pairs_table

OPEN_LOOP = (("cumulative:L2_avg", "L2 m (cum.)", 3), ("cumulative:col_avg", "col % (cum.)", 3),
             ("at-step:L2_avg", "L2 m (at-step)", 3), ("at-step:col_avg", "col % (at-step)", 3))  # fmt: skip


class BadInput(ValueError):
    """A source file that is missing, not JSON, or lacks what this page reads."""


def read_source(path: str, needs: tuple[str, ...]) -> dict[str, Any]:
    """The JSON at `path`, which must hold every key in `needs`."""
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise BadInput(f"{path}: no such file") from None
    except (OSError, json.JSONDecodeError) as err:
        raise BadInput(f"{path}: not readable as JSON ({err})") from None
    missing = [k for k in needs if not isinstance(data, dict) or k not in data]
    if missing:
        raise BadInput(f"{path}: lacks {', '.join(missing)} (expected the output of the script named in --help)")
    return data


def summary_lines(pairs: list[tuple[str, str, dict]], studies: list[tuple[str, dict]]) -> list[str]:
    """The page's markdown from the loaded sources (title, path, data) and (path, data)."""
    lines = ["# The GameAD study on one page (issue 12)", "",
             "Every number is copied from the file its section names (experiments/study/study_summary.py recomputes "
             "nothing). "
             "Differences are B − A on the same training seed, family and episode seed, with bootstrap 95 % CIs "
             "over training seeds and, within them, episodes; McNemar: exact two-sided, b = only B collides, "
             "c = only A.", ""]  # fmt: skip
    for title, path, data in pairs:
        lines += [f"## {title}", "", f"From `{path}` (commit `{data['commit']}`).", "", *pairs_table(data["rows"]), ""]
    for path, data in studies:
        val = {n: r for n, r in data.get("validation_closed_loop", {}).items() if r.get("episodes")}
        if not val:
            continue
        choice = data.get("choice", {})
        lines += [f"## Defaults chosen on validation seeds (`{path}`)", "",
                  f"Rule: {choice.get('rule', '?')}. Chosen: **{choice.get('chosen') or 'none'}**.", "",
                  "| candidate | val episodes | col % | DS | RC % |", "|---|---|---|---|---|"]  # fmt: skip
        for name, row in val.items():
            s = row["scores"]
            lines.append(f"| {name} | {row['episodes']} | {s['collision']:.1f} | {s['driving_score']:.1f} | "
                         f"{s['route_completion']:.1f} |")  # fmt: skip
        lines.append("")
    lines += ["## Open loop, test scenes", "",
              "Mean over the source's training seeds; GT command. A model is shown once, from the first source that "
              "has it.", "",
              "| variant | rescoring | seeds | " + " | ".join(h for _, h, _ in OPEN_LOOP) + " | source |",
              "|---|---|---|" + "---|" * len(OPEN_LOOP) + "---|"]  # fmt: skip
    shown = set()
    for path, data in studies:
        for key, row in data.get("open_loop", {}).items():
            variant, split, rescoring = key.split(":")
            if split != "test" or not row.get("seeds") or (variant, rescoring, str(row["seeds"])) in shown:
                continue  # the same model's row from an earlier source is not repeated
            shown.add((variant, rescoring, str(row["seeds"])))
            cells = [f"{row['mean'][k]:.{d}f}" if row["mean"].get(k) is not None else "-" for k, _, d in OPEN_LOOP]
            lines.append(f"| {variant} | {rescoring} | {row['seeds']} | " + " | ".join(cells) + f" | `{path}` |")
    lines += ["", "## Sources", ""]
    for title, path, data in pairs:
        lines.append(f"- `{path}` ({title}): commit `{data['commit']}`, `{data['command']}`")
    for path, data in studies:
        lines.append(f"- `{path}`: commit `{data['commit']}`, `{data['command']}`")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", nargs=2, action="append", default=[], metavar=("TITLE", "JSON"),
                        help="an experiments/study/paired_episodes.py result (its rows become one table)")  # fmt: skip
    parser.add_argument(
        "--study",
        action="append",
        default=[],
        metavar="JSON",
        help="a `gamead study` report (study.json): its validation choice and open-loop rows",
    )
    parser.add_argument("--out", required=True, help="writes OUT.json and OUT.md")
    args = parser.parse_args(argv)
    if not args.pairs and not args.study:
        parser.error("name at least one --pairs or --study source")
    start = time.perf_counter()
    try:
        pairs = [(title, path, read_source(path, ("rows", "commit", "command"))) for title, path in args.pairs]
        studies = [(path, read_source(path, ("commit", "command", "open_loop"))) for path in args.study]
    except BadInput as err:
        print(f"study_summary.py: error: {err}", file=sys.stderr)
        return 2
    lines = summary_lines(pairs, studies)
    result = {"sources": {"pairs": [[t, p] for t, p, _ in pairs], "studies": [p for p, _ in studies]},
              "command": "python " + " ".join(sys.argv), "commit": checkout_commit(__file__),
              "seconds": time.perf_counter() - start}  # fmt: skip
    lines += ["", f"Page written at commit `{result['commit']}` by `{result['command']}`."]
    write_results(args.out, result, lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
