"""Trained checkpoints driven with MRSA / RCES settings changed at inference only, paired with them as trained.

A cheap cause test for issue 12: no retraining, only MRSA's top-M, beta, normalisation reading and layer-0 motion, or
RCES's match temperature differ (none of them has weights, so the state dict is the trained one). Each override
writes a derived checkpoint `OUT/models/<run>__<override>/checkpoint.pt`, drives the same episode seeds (PID ego)
as the checkpoint as trained, and is paired with it: the difference with a bootstrap 95 % CI over training seeds
(checkpoints) and episodes, and an exact McNemar test on collisions (gamead.metrics.paired.paired_difference, the
checkpoint as trained as A, the override as B: only_b = only the override collides). Run on the validation seeds
(30000+), never on the study's test seeds.

    OMP_NUM_THREADS=1 .venv/bin/python -m experiments.study.inference_probe \
        --checkpoints runs/study/models/gamead-seed0/checkpoint.pt runs/study/models/gamead-seed1/checkpoint.pt \
        --family merge --episodes 60 --seed 30000 --out runs/probe --results results/inference_probe_merge \
        --override beta0:beta=0 --override all_agents:top_m=50 --override absolute:normalise=absolute
"""

from __future__ import annotations

import argparse
import copy
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from gamead.io import atomic_open, write_json
from gamead.metrics.paired import PAIRED_KEYS, SCALES, paired_difference, paired_score

KINDS = {
    "mrsa.beta": float,
    "mrsa.top_m": int,
    "mrsa.normalise": str,
    "mrsa.cv_motion": lambda s: s.lower() in ("1", "true", "yes"),
    "rces.temperature": float,
    "planner.risk_select": float,
    "planner.rescore_motion_modes": int,
}
"""What an override may change: module.field (a bare field is MRSA's; "planner" is PlannerConfig, whose risk_select
is the risk-aware mode choice, MRSA on or off, and rescore_motion_modes how many of each agent's most likely motion
modes rescoring checks). No field has weights. rces.temperature 1e-6
makes RCES's match strength exp(-d / temperature) 0 for any past plan that is not identical: RCES off in effect."""


def bad_input(message: str) -> SystemExit:
    """Print a one-line error about bad input and return the SystemExit to raise: exit code 2, as the gamead CLI."""
    print(f"inference_probe.py: error: {message}", file=sys.stderr)
    return SystemExit(2)


def parse_override(text: str) -> tuple[str, dict]:
    """'name:key=value,key=value' (keys as KINDS, a bare key is MRSA's) -> (name, {module.field: value}); exit 2 on a
    malformed one."""
    name, _, body = text.partition(":")
    changes = {}
    for part in filter(None, body.split(",")):
        key, _, value = part.partition("=")
        key = key if "." in key else f"mrsa.{key}"
        if key not in KINDS or not value:
            raise bad_input(f"--override {text!r}: expected name:key=value,... with keys {sorted(KINDS)}")
        changes[key] = KINDS[key](value)
    if not name.isidentifier() or not changes:
        raise bad_input(f"--override {text!r}: expected name:key=value,... (name an identifier)")
    return name, changes


def derive(checkpoint: Path, name: str, changes: dict, out: Path) -> Path:
    """A copy of the checkpoint whose module configs have the changes (weights untouched). An existing copy is reused
    only when its `derived.json` names the same source bytes (sha256) and changes; otherwise it is written again."""
    from gamead.io import file_sha256

    target = out / "models" / f"{checkpoint.parent.name}__{name}" / "checkpoint.pt"
    made_from = {"source": str(checkpoint), "sha256": file_sha256(checkpoint), "changes": changes}
    record = target.parent / "derived.json"
    if target.is_file() and record.is_file() and json.loads(record.read_text()) == made_from:
        return target
    state = torch.load(checkpoint, map_location="cpu", weights_only=True)
    cfg = copy.deepcopy(state["config"])
    for key, value in changes.items():
        module, field = key.split(".")
        if module == "planner":
            cfg["planner"][field] = value
            continue
        if cfg["modules"].get(module) is None:
            raise bad_input(f"{checkpoint}: {module.upper()} is off in this checkpoint; cannot set {key}")
        cfg["modules"][module][field] = value
    state = {key: state[key] for key in ("model", "config", "step")} | {"config": cfg}
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_suffix(".tmp")
    torch.save(state, tmp)
    tmp.replace(target)
    write_json(made_from, record)
    return target


def checkpoint_means(runs: list[dict[int, dict]]) -> dict[str, float]:
    """{score: the mean over checkpoints of each checkpoint's mean (scaled as gamead.metrics.paired.SCALES)}."""
    return {key: float(np.mean([np.mean([SCALES[key] * paired_score(r, key) for r in run.values()]) for run in runs]))
            for key in PAIRED_KEYS}  # fmt: skip


def run_jobs(jobs: list[list[str]], workers: int) -> None:
    """Run the closed-loop commands, `workers` at a time (each resumes its own episodes)."""
    running: list[subprocess.Popen] = []
    for job in jobs:
        while len(running) >= workers:
            running = [p for p in running if p.poll() is None]
            time.sleep(0.5)
        running.append(subprocess.Popen(job, stdout=subprocess.DEVNULL))
    for proc in running:
        proc.wait()


def main(argv: list[str] | None = None) -> int:
    from gamead.sim.closed_loop import ClosedLoopConfig, finished_episodes

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoints", nargs="+", required=True, type=Path)
    parser.add_argument("--family", required=True)
    parser.add_argument("--episodes", type=int, default=60)
    parser.add_argument("--seed", type=int, default=30_000)
    parser.add_argument("--override", action="append", default=[], help="name:key=value,... (keys: KINDS)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--results", type=Path, required=True, help="writes RESULTS.md and RESULTS.json")
    args = parser.parse_args(argv)
    overrides = dict(parse_override(text) for text in args.override)
    for ckpt in args.checkpoints:
        if not ckpt.is_file():
            raise bad_input(f"--checkpoints: {ckpt}: no such checkpoint")
    runs = {(ckpt, "as_trained"): ckpt for ckpt in args.checkpoints}
    for ckpt in args.checkpoints:
        for name, changes in overrides.items():
            runs[(ckpt, name)] = derive(ckpt, name, changes, args.out)
    start = time.perf_counter()
    jobs = [[sys.executable, "-m", "gamead", "closed-loop", "--planner", str(path), "--family", args.family,
             "--episodes", str(args.episodes), "--seed", str(args.seed), "--ego", "pid", "--out",
             str(args.out / "closed_loop")] for path in runs.values()]  # fmt: skip
    run_jobs(jobs, args.workers)
    seconds = time.perf_counter() - start
    episodes = {key: finished_episodes(ClosedLoopConfig(planner=str(path), family=args.family,
                                                        out=str(args.out / "closed_loop"), episodes=args.episodes,
                                                        seed=args.seed, ego="pid"))
                for key, path in runs.items()}  # fmt: skip
    seeds = list(range(args.seed, args.seed + args.episodes))
    result = {"command": "python " + " ".join(sys.argv), "family": args.family, "seeds": [seeds[0], seeds[-1]],
              "checkpoints": [str(c) for c in args.checkpoints], "overrides": overrides, "wall_seconds": seconds,
              "means": {}, "diff": {}, "mcnemar": {}}  # fmt: skip
    names = ["as_trained", *overrides]
    for name in names:
        runs_of = [{s: r for s, r in episodes[(ckpt, name)].items() if s in seeds} for ckpt in args.checkpoints]
        result["means"][name] = checkpoint_means(runs_of)
        if name == "as_trained":
            continue
        trained = [{s: r for s, r in episodes[(ckpt, "as_trained")].items() if s in seeds} for ckpt in args.checkpoints]
        paired = paired_difference(dict(enumerate(zip(trained, runs_of, strict=True))), PAIRED_KEYS)
        result["diff"][name] = {key: {k: d[k] for k in ("mean", "ci_low", "ci_high")}
                                for key, d in paired["scores"].items()}  # fmt: skip
        result["mcnemar"][name] = paired["mcnemar"]
    write_json(result, args.results.with_suffix(".json"))
    lines = [f"# Inference-time module overrides, {args.family}, episode seeds {seeds[0]}..{seeds[-1]}", "",
             f"Command: `{result['command']}`. Checkpoints: {', '.join(f'`{c}`' for c in result['checkpoints'])}. "
             f"Wall time {seconds / 60:.1f} min ({args.workers} closed-loop processes).", "",
             "Each override changes only module settings at inference (same weights); Δ = override − as trained on "
             "the same checkpoint and episode seed, bootstrap 95 % CI over checkpoints and episodes.", "",
             "| setting | what | col % | DS | RC % | Δcol [95 % CI] | ΔDS [95 % CI] | ΔRC [95 % CI] "
             "| McNemar b / c, p |",
             "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for name in names:
        m = result["means"][name]
        what = ", ".join(f"{k}={v}" for k, v in overrides.get(name, {}).items()) or "the trained config"
        row = f"| {name} | {what} | {m['collision']:.1f} | {m['driving_score']:.1f} | {m['route_completion']:.1f} |"
        if name == "as_trained":
            row += " - | - | - | - |"
        else:
            for key in PAIRED_KEYS:
                d = result["diff"][name][key]
                row += f" {d['mean']:+.1f} [{d['ci_low']:+.1f}, {d['ci_high']:+.1f}] |"
            mc = result["mcnemar"][name]
            row += f" {mc['only_b']} / {mc['only_a']}, {mc['p']:.3g} |"
        lines.append(row)
    with atomic_open(args.results.with_suffix(".md"), "w") as handle:
        handle.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
