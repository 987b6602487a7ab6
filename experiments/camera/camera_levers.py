"""Experiment: what each of issue 30's levers does to a camera detector fitted to a few scenes, paired by seed.

Every variant is tiny-camera stage 1 trained on the same scenes with the same seed and steps, then scored on those same
scenes with the memory carried (gamead.evaluate.detection_by_range): car AP within 30 m (mean over the 0.5 / 1 / 2 / 4 m
thresholds), the share of vehicles found within 4 m per 10 m band, and the found boxes' median score. A lever's row is
`range30` plus that one lever, so its difference to `range30` at the same seed is the lever's effect; `old` is the
preset as it was (targets within 50 m), `all` every lever together. `recipe` is the preset as it is, and
`recipe-denoise` the preset plus Sparse4D v3's denoising groups (DenoiseConfig's defaults), `recipe-distinct` the
preset with seeds at least 2 m apart (Aux2DConfig.seed_radius), `recipe-layers4` the preset with 4 decoder layers
instead of 2 (more layers in which self-attention can tell duplicates apart), `recipe-prenorm` the preset with the
reference's layer norm on the FFN's input (DecoderConfig.ffn_pre_norm; the presets have it since it was measured,
so from then on it equals `recipe`); their Δ is to `recipe`.

    OMP_NUM_THREADS=1 .venv/bin/python -m experiments.camera.camera_levers --data runs/levers/world \
        --scenes highway-000000 city-000000 --steps 300 --jobs range30/0 depth/0 ... --runs runs/levers
    .venv/bin/python -m experiments.camera.camera_levers --runs runs/levers --report results/camera_levers/levers_300

A job whose run directory already holds a `levers.json` of the same config, store (its path and the fingerprint
`gamead.train.data_record` gives, so a store recorded again at the same path is trained on again), scenes and steps
is not redone,
so the jobs of one call can be split over two processes and the report gathered at the end; any other file there is
trained again over.
"""

from __future__ import annotations

import argparse
import json
import shlex
import statistics
import sys
import time
from pathlib import Path
from typing import Any

from gamead.config import (
    REFERENCE_MATCH_WEIGHTS,
    Aux2DConfig,
    CameraConfig,
    DenoiseConfig,
    DepthConfig,
    ExperimentConfig,
    get_config,
)
from gamead.evaluate import detection_by_range
from gamead.io import checkout_commit, write_json, write_results

RANGE30 = {"camera__detection__loss__target_range": 30.0}
LEVER_CHANGES: dict[str, dict[str, Any]] = {
    "depth": {"camera__dense_depth": DepthConfig()},
    "aux2d": {"camera__aux2d": Aux2DConfig()},
    "seeds": {"camera__aux2d": Aux2DConfig(seed_fraction=0.3)},
    "memory": {"camera__detection__bank__memory_threshold": 0.2},
    "reference": {"camera__detection__loss__match_code_weights": REFERENCE_MATCH_WEIGHTS, "train__min_lr_ratio": 1e-3},
    "decoder": {"camera__decoder__first_layer_attention": False, "camera__decoder__detach_anchors": False},
}
"""Each lever's config changes on top of range30."""
TUNING: dict[str, dict[str, Any]] = {
    "seeds50": {"camera__aux2d": Aux2DConfig(seed_fraction=0.5)},
    "seeds-lr6e-4": {"camera__aux2d": Aux2DConfig(seed_fraction=0.3), "train__lr": 6e-4},
    "seeds50-lr6e-4": {"camera__aux2d": Aux2DConfig(seed_fraction=0.5), "train__lr": 6e-4},
    "seeds-memory": {"camera__aux2d": Aux2DConfig(seed_fraction=0.3), "camera__detection__bank__memory_threshold": 0.2},
}
"""Settings tried around the seeded queries, each on top of range30 (after the lever table: seeds were the lever)."""
RECIPE_CHANGES: dict[str, dict[str, Any]] = {
    "recipe-denoise": {"camera__detection__denoise": DenoiseConfig()},
    "recipe-distinct": {"camera__aux2d__seed_radius": 2.0},
    "recipe-layers4": {"camera__decoder__num_layers": 4},
    "recipe-prenorm": {"camera__decoder__ffn_pre_norm": True},
}
"""Levers tried on top of the preset as it is (`recipe`), after the recipe was set."""
VARIANTS = ["old", "range30", *LEVER_CHANGES, "all", *TUNING, "recipe", *RECIPE_CHANGES]


def reference_of(name: str) -> str:
    """The variant a variant's Δ is taken against: `recipe` for the levers on the recipe, `range30` for the rest."""
    return "recipe" if name in RECIPE_CHANGES else "range30"


def variant_config(name: str, preset: str = "tiny-camera") -> ExperimentConfig:
    """The stage-1 config of a variant (module docstring): `recipe` is the preset as it is (tiny-camera or
    small-camera) and `recipe-...` the preset with that lever; every other one starts from tiny-camera with every
    lever off (CameraConfig's defaults and no cosine floor: the preset before issue 30)."""
    if name == "recipe" or name in RECIPE_CHANGES:
        return get_config(preset).replace(camera__stage=1, **RECIPE_CHANGES.get(name, {}))
    cfg = get_config("tiny-camera").replace(camera=CameraConfig(), train__min_lr_ratio=0.0, camera__stage=1)
    if name == "old":
        return cfg
    changes = dict(RANGE30)
    for lever, extra in LEVER_CHANGES.items():
        if name in (lever, "all"):
            changes.update(extra)
    if name == "all":  # seeds and aux2d share one head: the seeded one
        changes["camera__aux2d"] = LEVER_CHANGES["seeds"]["camera__aux2d"]
    changes.update(TUNING.get(name, {}))
    return cfg.replace(**changes)


def run_job(job: str, args: argparse.Namespace) -> dict[str, Any]:
    """Train and score one `variant/seed` job (or read its finished result)."""
    from gamead.data.loader import FrameDataset
    from gamead.train import data_record, train

    name, seed = job.split("/")
    out = Path(args.runs) / f"{name}-seed{seed}"
    done = out / "levers.json"
    cfg = variant_config(name, args.preset)
    store = data_record(FrameDataset(args.data, scenes=args.scenes, cameras=False))
    if done.is_file():  # reused only when it computed the same thing: config, store, steps and scenes
        result = json.loads(done.read_text())
        same = result.get("config") == cfg.to_dict() and result.get("store") == store
        if same and result["steps"] == args.steps and result["scenes"] == args.scenes:
            return result
    start = time.perf_counter()
    train(cfg, args.data, out, scenes=args.scenes, steps=args.steps, seed=int(seed),
          progress=False, overwrite=True)  # fmt: skip
    trained = time.perf_counter() - start
    scored = detection_by_range(str(out / "checkpoint.pt"), args.data, args.scenes, batch_size=2)
    losses = json.loads((out / "losses.json").read_text())
    result = {
        "variant": name, "preset": args.preset if name == "recipe" or name in RECIPE_CHANGES else "tiny-camera",
        "seed": int(seed),
        "steps": args.steps, "scenes": args.scenes, "data": str(args.data), "store": store, "config": cfg.to_dict(),
        "commit": checkout_commit(__file__),
        "command": shlex.join(["python", "-m", "experiments.camera.camera_levers", *sys.argv[1:]]),
        "train_seconds": trained,
        "probe": scored, "first_loss": _mean_total(losses[:25]), "last_loss": _mean_total(losses[-25:]),
    }  # fmt: skip
    write_json(result, done)
    return result


def _mean_total(records: list[dict[str, Any]]) -> float:
    values = [r["total"] for r in records if "total" in r]
    return statistics.fmean(values) if values else float("nan")


def report(runs: str, out: str) -> None:
    results = [json.loads(p.read_text()) for p in sorted(Path(runs).glob("*/levers.json"))]
    if not results:
        raise SystemExit(f"camera_levers.py: error: --runs {runs}: no finished job (no */levers.json)")
    by = {(r["variant"], r["seed"]): r for r in results}
    seeds = sorted({r["seed"] for r in results})
    first = results[0]
    lines = [
        "# Issue 30's levers on a camera detector fitted to a few scenes (experiments/camera/camera_levers.py)", "",
        f"{first.get('preset', 'tiny-camera')} stage 1, {first['steps']} steps at batch 2, scenes "
        f"{', '.join(first['scenes'])} (trained and scored on the same scenes), seeds {seeds}. "
        f"Commit(s) {sorted({r['commit'] for r in results})}; "
        f"command of the first job: `{first['command']}`. Car AP within 30 m is the mean over the 0.5 / 1 / 2 / 4 m "
        "thresholds; found = a prediction of the class within 4 m among the frame's 50 best; score = the median "
        "score of the found boxes; Δ = the variant minus range30 at the same seed (a lever on the recipe, "
        "recipe-...: minus recipe).", "",
        "| variant | seed | car AP ≤30 m | Δ car AP | found % 0-10 / 10-20 / 20-30 m | score 10-20 m "
        "| loss first → last 25 | train s |", "|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for name in VARIANTS:
        for seed in seeds:
            r = by.get((name, seed))
            if r is None:
                continue
            ap = r["probe"]["ap"]["30.0"]["AP_car"]
            ref = by.get((reference_of(name), seed))
            delta = "" if ref is None or ref is r else f"{ap - ref['probe']['ap']['30.0']['AP_car']:+.3f}"
            bands = r["probe"]["bands"]
            found = " / ".join(f"{100 * b['found']:.0f}" for b in bands)
            lines.append(f"| {name} | {seed} | {ap:.3f} | {delta} | {found} | {bands[1]['score']:.3f} | "
                         f"{r['first_loss']:.1f} → {r['last_loss']:.1f} | {r['train_seconds']:.0f} |")  # fmt: skip
    write_results(out, {"runs": results}, lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", help="a record store with cameras")
    p.add_argument("--scenes", nargs="+", help="the scenes trained on and scored")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--preset", default="tiny-camera", help="the preset of the `recipe` variant")
    p.add_argument("--jobs", nargs="+", default=[], help=f"variant/seed, variants {VARIANTS}")
    p.add_argument("--runs", default="runs/levers")
    p.add_argument("--report", default=None, help="gather the finished jobs into REPORT.md / REPORT.json")
    args = p.parse_args(argv)
    for job in args.jobs:
        name, _, seed = job.partition("/")
        if name not in VARIANTS or not seed.isdigit():
            print(f"camera_levers.py: error: --jobs {job}: expected variant/seed with a variant of {VARIANTS}",
                  file=sys.stderr)  # fmt: skip
            return 2
    if args.jobs and (not args.data or not args.scenes or not Path(args.data).is_dir()):
        print(
            "camera_levers.py: error: --data (an existing store) and --scenes are needed to run jobs", file=sys.stderr
        )
        return 2
    import torch

    torch.set_num_threads(1)
    for job in args.jobs:
        r = run_job(job, args)
        print(f"{job}: car AP<=30 m {r['probe']['ap']['30.0']['AP_car']:.3f} ({r['train_seconds']:.0f} s)", flush=True)
    if args.report:
        report(args.runs, args.report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
