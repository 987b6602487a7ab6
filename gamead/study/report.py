"""The study's report: results/study.md, study.json and the loss curves, from what is on disk."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gamead.io import atomic_open, write_json
from gamead.metrics.paired import PAIRED_KEYS, mean_scores
from gamead.study.paired import CLOSED_KEYS, compare, episodes_of
from gamead.study.plan import BASELINE, VAL_LOSSES, VARIANTS, StudyConfig, Task, open_loop_dir, run_dir, split_scenes
from gamead.study.replays import REPLAYS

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
                value = metrics[key]
                assert isinstance(value, int | float), f"{key}: {value!r}"  # the OPEN_COLUMNS metrics are numbers
                per_seed.setdefault(f"{convention}:{key}", []).append(float(value))
    return {"seeds": seeds, "mean": {k: float(np.mean(v)) for k, v in per_seed.items()},
            "std": {k: float(np.std(v)) for k, v in per_seed.items()}}  # fmt: skip


def loss_curves(cfg: StudyConfig, variant: str, seed: int) -> dict[str, list]:
    """Train loss (mean per chunk) and held-out loss (after each chunk) of one run."""
    from gamead.train import LOSS_LOG

    run = run_dir(cfg, variant, seed)
    val_curve = []
    train_curve = chunk_means(json.loads((run / LOSS_LOG).read_text()), cfg.chunk) if (run / LOSS_LOG).is_file() else []
    plan_l1 = []
    if (run / VAL_LOSSES).is_file():
        rows = json.loads((run / VAL_LOSSES).read_text())
        val_curve = [[r["step"], r["total"]] for r in rows]
        plan_l1 = [[r["step"], r["plan_reg"]] for r in rows if "plan_reg" in r]
    return {"train": train_curve, "val": val_curve, "val_plan_reg": plan_l1}


def chunk_means(losses: Sequence[Mapping[str, Any]], chunk: int) -> list[list[float]]:
    """[last step, mean total loss] of each whole chunk of a run's loss log (train.LOSS_LOG rows)."""
    return [[losses[end - 1]["step"], float(np.mean([r["total"] for r in losses[end - chunk : end]]))]
            for end in range(chunk, len(losses) + 1, chunk)]  # fmt: skip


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


def code_commit() -> str:
    """The commit of the gamead code that runs (its own checkout, which need not be the working directory's), with a
    note when the package's files differ from it."""
    here = str(Path(__file__).resolve().parent.parent)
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
    ablations = {v: compare(cfg, v, families, "test", cfg.other_episodes, cfg.test_seed, reference="gamead")
                 for v in cfg.variants if VARIANTS[v].group == "ablation" and "gamead" in cfg.variants}  # fmt: skip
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
        "commit": code_commit(),
        "starts": starts,
        "command": command,
        "config": dataclasses.asdict(cfg),
        "families": list(families),
        "scenes": {k: len(v) for k, v in splits.items()},
        "closed_loop": closed,
        "closed_loop_norescore": norescore,
        "ablations_vs_gamead": ablations,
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
    return {"episodes": len(records), "scores": mean_scores(records.values(), CLOSED_KEYS)}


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
    return f"{mc['only_b']} / {mc['only_a']}, {mc['p']:.3g}" if mc else "-"


def markdown(data: Mapping[str, Any], cfg: StudyConfig, curves: Path | None) -> str:
    """results/study.md from `gather`'s data: one section per part of the study, each a function below."""
    lines = [
        *_header(data, cfg),
        *_closed_loop_section(data["closed_loop"]),
        *_per_family_section(data["closed_loop"]),
        *_ablation_section(data.get("ablations_vs_gamead", {})),
        *_norescore_section(data["closed_loop_norescore"], cfg),
        *_open_loop_section(data["open_loop"], cfg),
        *_choice_section(data),
        *_replays_section(data["replays"], cfg),
        *_training_section(data["curves"], curves),
        *_timings_section(data["timings"]),
        "",
        f"Raw data: `study.json`; episodes and models under `{cfg.out}`.",
        "",
    ]
    return "\n".join(lines)


def _header(data: Mapping[str, Any], cfg: StudyConfig) -> list[str]:
    """The title, the commit, command and runs, the data and settings, and how differences are read."""
    return [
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
    ]


def _closed_loop_section(closed: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """Every variant's test scores and its paired difference to the baseline."""
    lines = [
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
    return lines


def _per_family_section(closed: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """GameAD against the baseline family by family (the header only when GameAD is not in the study)."""
    lines = ["", "### Per family (GameAD minus baseline, Δcol [95 % CI]; col % of each)", "",
             "| family | episodes | GameAD col % | baseline col % | Δcol | ΔRC | McNemar b / c, p |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    if "gamead" not in closed:
        return lines
    for fam, row in closed["gamead"]["per_family"].items():
        base = closed[BASELINE]["per_family"][fam]["scores"]
        cells = [fam, str(row["episodes"]), _f(row["scores"]["collision"]), _f(base["collision"]),
                 _diff_cell(row["diff"].get("collision")), _diff_cell(row["diff"].get("route_completion")),
                 _mc_cell(row.get("mcnemar"))]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _ablation_section(ablations: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """Each module's removal against GameAD."""
    lines = ["", "### Each module removed, against GameAD (same seeds: removal minus GameAD)", "",
             "Positive Δcol: removing the module adds collisions, so the module pays for itself; the goal is no "
             "module whose removal lowers collisions.", "",
             "| removed | episodes | Δcol [95 % CI] | ΔDS [95 % CI] | ΔRC [95 % CI] | McNemar b / c, p |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for name, row in ablations.items():
        d = row["diff"]
        cells = [name.removeprefix("no_").upper(), str(row["episodes"]), _diff_cell(d.get("collision")),
                 _diff_cell(d.get("driving_score")), _diff_cell(d.get("route_completion")),
                 _mc_cell(row.get("mcnemar"))]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _norescore_section(norescore: Mapping[str, Mapping[str, Any]], cfg: StudyConfig) -> list[str]:
    """The main variants with collision-aware rescoring off."""
    lines = ["", f"## Closed loop with rescoring off (training seed {cfg.main_seeds[0]}, "
             f"{cfg.norescore_episodes} test episodes per family)", "",
             "| variant | episodes | col % | DS | RC % | SR % | Δcol [95 % CI] | McNemar b / c, p |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for name, row in norescore.items():
        s, mc_cell = row["scores"], _mc_cell(row.get("mcnemar"))
        lines.append(f"| {name} | {row['episodes']} | {_f(s['collision'])} | {_f(s['driving_score'])} | "
                     f"{_f(s['route_completion'])} | {_f(s['success'])} | {_diff_cell(row['diff'].get('collision'))} | "
                     f"{mc_cell} |")  # fmt: skip
    return lines


def _open_loop_section(open_loop: Mapping[str, Mapping[str, Any]], cfg: StudyConfig) -> list[str]:
    """Open-loop test metrics per variant and rescoring flag, both conventions, mean (± std) over training seeds."""
    lines = ["", "## Open loop, test scenes", "",
             "Mean over training seeds (± std over seeds). Cumulative convention (SparseDrive) and at-step; GT "
             "command.", "", "| variant | rescoring | seeds | "
             + " | ".join(f"{label} (cum.)" for _, label in OPEN_COLUMNS) + " | "
             + " | ".join(f"{label} (at-step)" for _, label in OPEN_COLUMNS) + " |",
             "|---|---|---|" + "---|" * (2 * len(OPEN_COLUMNS))]  # fmt: skip
    for name in cfg.variants:
        for flag in ("on", "off"):
            row = open_loop[f"{name}:test:{flag}"]
            if row["seeds"]:
                lines.append(f"| {name} | {flag} | {row['seeds']} | " + " | ".join(_open_loop_cells(row)) + " |")
    return lines


def _open_loop_cells(row: Mapping[str, Any]) -> list[str]:
    """One open-loop row's cells: each OPEN_COLUMNS metric, cumulative then at-step, with its spread over seeds."""
    cells = []
    for conv in ("cumulative", "at-step"):
        for key, _ in OPEN_COLUMNS:
            k = f"{conv}:{key}"
            spread = f" ± {_f(row['std'][k], 2)}" if len(row["seeds"]) > 1 else ""
            cells.append(_f(row["mean"][k], 3) + ("" if not math.isfinite(row["mean"][k]) else spread))
    return cells


def _choice_section(data: Mapping[str, Any]) -> list[str]:
    """The candidate defaults on the validation split and the one the rule chose."""
    lines = ["", "## Choosing the defaults (validation scenes and seeds only)", "",
             f"Rule: {data['choice']['rule']}. Chosen: **{data['choice']['chosen'] or 'not yet (no episodes)'}**.", "",
             "| candidate | what | val episodes | col % | DS | RC % | val L2 m (cum.) | val col % (cum.) |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for name, row in data["validation_closed_loop"].items():
        ol = data["open_loop"].get(f"{name}:val:on", {"mean": {}})["mean"]
        s = row["scores"]
        lines.append(f"| {name} | {VARIANTS[name].about} | {row['episodes']} | {_f(s['collision'])} | "
                     f"{_f(s['driving_score'])} | {_f(s['route_completion'])} | {_f(ol.get('cumulative:L2_avg'), 3)} | "
                     f"{_f(ol.get('cumulative:col_avg'), 3)} |")  # fmt: skip
    return lines


def _replays_section(replays: Sequence[Mapping[str, Any]], cfg: StudyConfig) -> list[str]:
    """Links to the side-by-side GIFs of discordant episodes (nothing when there are none)."""
    if not replays:
        return []
    lines = [
        "",
        "## Replays of discordant episodes",
        "",
        f"Test episodes (training seed {cfg.main_seeds[0]}) where exactly one of the two collides; each GIF "
        "shows both drives side by side (BEV, chosen and other plans, attention on agents, MRSA risk).",
        "",
    ]
    return lines + [f"- [{r['family']} seed {r['seed']}: only {r['collided']} collides]({r['file']})" for r in replays]


def _training_section(runs: Mapping[str, Mapping[str, list]], curves: Path | None) -> list[str]:
    """The loss curves' picture and, per run, its final train loss and its held-out loss and plan L1."""
    lines = ["", "## Training", ""]
    if curves is not None:
        lines += [f"![train and held-out loss]({curves.name})", ""]
    lines += ["The total loss holds each variant's own terms (GameAD adds SPA's anchor loss), so compare totals "
              "within a variant; the plan L1 (`plan_reg`, winner-takes-all on the GT command's modes) is the same "
              "term for all.", "",
              "| run | final train loss (last chunk) | held-out loss: first → last (steps) | held-out plan L1: first "
              "→ last |", "|---|---|---|---|"]  # fmt: skip
    for run, curve in runs.items():
        if not curve["train"] and not curve["val"]:
            continue
        tr = _f(curve["train"][-1][1], 3) if curve["train"] else "-"
        val = curve["val"]
        vl = f"{val[0][1]:.3f} → {val[-1][1]:.3f} ({val[0][0]}..{val[-1][0]})" if val else "-"
        pl = curve.get("val_plan_reg") or []
        l1 = f"{pl[0][1]:.3f} → {pl[-1][1]:.3f}" if pl else "-"
        lines.append(f"| {run} | {tr} | {vl} | {l1} |")
    return lines


def _timings_section(timings: Sequence[Mapping[str, Any]]) -> list[str]:
    """Worker time per kind of task."""
    lines = ["", "## Wall time of each part (2 cores, `workers` processes of one thread each)", ""]
    by_kind: dict[str, float] = {}
    for t in timings:
        kind = t["task"].split(" ")[0]
        by_kind[kind] = by_kind.get(kind, 0.0) + t["seconds"]
    return lines + (
        [f"- {kind}: {sec / 60:.1f} min of worker time" for kind, sec in by_kind.items()] or ["- nothing yet"]
    )


def pairs_table(rows: dict[str, dict[str, Any]]) -> list[str]:
    """Markdown of paired comparisons as a pairs file holds them (experiments/study/paired_episodes.py's `rows`: per
    comparison its pairs, per PAIRED_KEYS score each side's mean `a`, `b` and the difference `diff` with its CI, and
    McNemar's counts): one row per comparison, each score A -> B with the difference, and McNemar's b / c and p."""
    lines = ["| comparison | pairs | col % A → B | Δcol [95 % CI] | DS A → B | ΔDS [95 % CI] | RC % A → B | "
             "ΔRC [95 % CI] | McNemar b / c, p |", "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for name, row in rows.items():
        groups = row["pairs_per_group"]
        cells = [name, str(row["pairs"]) + (f" ({' + '.join(map(str, groups))})" if len(groups) > 1 else "")]
        for key in PAIRED_KEYS:
            r = row[key]
            cells += [f"{r['a']:.1f} → {r['b']:.1f}", f"{r['diff']:+.1f} [{r['ci_low']:+.1f}, {r['ci_high']:+.1f}]"]
        mc = row["mcnemar"]
        cells.append(f"{mc['only_b']} / {mc['only_a']}, {mc['p']:.3g}")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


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
