"""GameAD vs the SparseDrive baseline, and each module switched off in turn (the paper's module ablation), in object
mode on held-out scenes; plus the attention-dilution study with the trained models.

Every variant trains from the same preset, data, seeds and steps; only `ModulesConfig` differs. Scenes are split by
sorted id: the last `--val-frac`, or every scene after the first `--train-scenes`, are held out (never seen in
training, nor by the k-means anchors, which are computed from a training-only view of the store). Metrics:
gamead.metrics.planning, cumulative convention, GT command at test time; L2 (m), collision (%), PRE (%, tau 2 s, sigma
5 m), TPC legacy and aligned (m).

Dilution (issue 4, item 7): synthetic scenes from bench/attention_dilution.py (agent 0 drives head-on at the ego, the
other N - 1 drive away 20-60 m off) turned into Frames; the trained GameAD (MRSA) and baseline (plain cross-attention)
models run on them; we report the last layer's plan-to-agent attention mass on agent 0, averaged over the 18 modes.

Everything resumes: each run directory keeps its checkpoint and its metrics.

    OMP_NUM_THREADS=1 nice -n 10 .venv/bin/python bench/ablation.py --data /tmp/w/world --steps 1000 --seeds 0
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from gamead.config import ExperimentConfig, get_config
from gamead.io import atomic_open, write_json
from gamead.study import training_view

VARIANTS: dict[str, tuple[str, ...]] = {
    "gamead": (),
    "baseline": ("spa", "mrsa", "rces"),
    "no_spa": ("spa",),
    "no_mrsa": ("mrsa",),
    "no_rces": ("rces",),
}
"""The modules each variant switches off (relative to the preset, which has every module on)."""

COLUMNS = ("L2_1s", "L2_2s", "L2_3s", "L2_avg", "col_avg", "PRE_avg", "TPC_avg", "TPC_aligned_avg")


def split_scenes(root: str, val_frac: float, train_count: int | None = None) -> tuple[list[str], list[str]]:
    """(training, held-out) scene ids: the first `train_count` sorted scenes and the rest, or the last val_frac."""
    from gamead.data.store import list_scenes

    scenes = list_scenes(root)
    if train_count is not None:
        if len(scenes) <= train_count:
            raise ValueError(f"{root}: {len(scenes)} scenes, need more than --train-scenes {train_count}")
        return scenes[:train_count], scenes[train_count:]
    if len(scenes) < 2:
        raise ValueError(f"{root}: need at least 2 complete scenes to hold some out, got {len(scenes)}")
    n_val = max(1, round(val_frac * len(scenes)))
    return scenes[:-n_val], scenes[-n_val:]


def variant_config(base: ExperimentConfig, name: str, seed: int) -> ExperimentConfig:
    return base.replace(**{f"modules__{module}": None for module in VARIANTS[name]}, train__seed=seed)


def train_variant(base: ExperimentConfig, name: str, seed: int, train_root: Path, runs: Path) -> float:
    """Train (resuming) one variant; returns the seconds this call took."""
    from gamead.train import train

    start = time.perf_counter()
    cfg = variant_config(base, name, seed)  # a finished run is reused; a larger --steps extends it
    train(cfg, train_root, runs / f"{name}-seed{seed}", resume=True, steps=cfg.train.steps, progress=False)
    return time.perf_counter() - start


def eval_variant(base: ExperimentConfig, name: str, seed: int, root: str, val: list[str], runs: Path) -> dict:
    """Evaluate one trained variant on the held-out scenes (cached per step and scene list); returns its record."""
    from gamead.checkpoint import CHECKPOINT
    from gamead.evaluate import METRICS_JSON, evaluate
    from gamead.train import LOSS_LOG

    cfg = variant_config(base, name, seed)
    run = runs / f"{name}-seed{seed}"
    metrics_path = run / "eval" / METRICS_JSON
    metrics = json.loads(metrics_path.read_text()) if metrics_path.is_file() else {}
    if metrics.get("step") != cfg.train.steps or metrics.get("val_scenes") != val:
        metrics = evaluate(run / CHECKPOINT, root, run / "eval", scenes=val, progress=False)
        metrics["val_scenes"] = val
        write_json(metrics, metrics_path)
    losses = json.loads((run / LOSS_LOG).read_text())
    tail = [r["total"] for r in losses[-50:]]
    return {
        "variant": name,
        "seed": seed,
        "modules": {k: getattr(cfg.modules, k) for k in ("spa", "mrsa", "rces")},
        "metrics": {k: metrics[k] for k in COLUMNS},
        "num_samples": metrics["num_samples"],
        "first_loss": losses[0]["total"],
        "final_loss_mean50": float(np.mean(tail)),
        "run": str(run),
    }


def eval_consistency_override(
    base: ExperimentConfig, seed: int, root: str, val: list[str], runs: Path, weight: float
) -> dict:
    """The trained GameAD checkpoint evaluated with RCES's consistency weight replaced at test time (a diagnostic:
    the fusion stays, only the term added to the mode choice changes)."""
    import dataclasses

    from gamead.checkpoint import CHECKPOINT, model_from_checkpoint
    from gamead.evaluate import RESULTS_NPZ, run_model
    from gamead.io import write_npz
    from gamead.metrics import planning

    name = f"gamead_rces_weight_{weight:g}"
    run = runs / f"gamead-seed{seed}"
    out = run / f"eval_{name}"
    cached = out / "metrics.json"
    metrics = json.loads(cached.read_text()) if cached.is_file() else {}
    if metrics.get("step") != base.train.steps or metrics.get("val_scenes") != val:
        model, _, state = model_from_checkpoint(run / CHECKPOINT)
        model.planner.rces.cfg = dataclasses.replace(model.planner.rces.cfg, consistency_weight=weight)
        rows = run_model(model, root, val, 8, progress=False)
        write_npz(out / RESULTS_NPZ, **rows)
        metrics = planning.evaluate_planning(planning.load_results(out / RESULTS_NPZ))
        metrics.update({"step": int(state["step"]), "val_scenes": val})
        write_json(metrics, cached)
    losses = json.loads((run / "losses.json").read_text())
    return {
        "variant": name,
        "seed": seed,
        "modules": {"spa": True, "mrsa": True, "rces": True},
        "metrics": {k: metrics[k] for k in COLUMNS},
        "num_samples": metrics["num_samples"],
        "first_loss": losses[0]["total"],
        "final_loss_mean50": float(np.mean([r["total"] for r in losses[-50:]])),
        "run": str(run),
    }


def dilution_frames(agents: int, scenes: int, seed: int) -> list:
    """Synthetic dilution scenes (bench/attention_dilution.py) as Frames: agent 0 is the head-on threat."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from attention_dilution import synthetic_scenes

    from gamead.types import HISTORY_STEPS, MOTION_STEPS, PLAN_STEPS, Command, empty_frame

    gen = torch.Generator().manual_seed(seed)
    pos, vel, _ = synthetic_scenes(scenes, agents, gen)
    frames = []
    t = 0.5 * np.arange(1, MOTION_STEPS + 1)
    for b in range(scenes):
        f = empty_frame(f"dilution-{b}", 0)
        p, v = pos[b].numpy().astype(np.float64), vel[b].numpy().astype(np.float64)
        yaw = np.arctan2(v[:, 1], v[:, 0])
        f.agent_boxes = np.stack([p[:, 0], p[:, 1], np.full(agents, 0.8), np.full(agents, 4.5),
                                  np.full(agents, 1.9), np.full(agents, 1.6), yaw], -1)  # fmt: skip
        f.agent_velocity = v
        f.agent_class = np.zeros(agents, dtype=np.int64)
        f.agent_track_id = np.arange(agents, dtype=np.int64)
        f.agent_num_points = np.full(agents, 10, dtype=np.int64)
        f.agent_future = p[:, None] + v[:, None] * t[None, :, None]
        f.agent_future_mask = np.ones((agents, MOTION_STEPS), dtype=bool)
        f.ego_history = np.stack([-4.0 * np.arange(HISTORY_STEPS, 0, -1), np.zeros(HISTORY_STEPS)], -1)
        f.ego_history_mask[:] = True
        f.ego_future = np.stack([4.0 * t[:PLAN_STEPS], np.zeros(PLAN_STEPS)], -1)
        f.command = Command.STRAIGHT
        frames.append(f.validate())
    return frames


@torch.no_grad()
def dilution_study(runs: dict[str, Path], agent_counts: list[int], scenes: int, seed: int) -> list[dict]:
    """Attention mass on the threat (agent 0) of each trained model's last planner layer, per agent count."""
    from gamead.checkpoint import CHECKPOINT, model_from_checkpoint
    from gamead.config import RiskConfig
    from gamead.planning.risk import risk_matrix
    from gamead.types import collate

    models = {name: model_from_checkpoint(run / CHECKPOINT)[0].eval() for name, run in runs.items()}
    rows = []
    for n in agent_counts:
        batch = collate(dilution_frames(n, scenes, seed))
        row: dict[str, float] = {"agents": n, "uniform": 1.0 / n}
        for name, model in models.items():
            out = model(batch)[0].planner
            row[name] = out.attention[..., 0].mean().item()  # (B, P) -> mean mass on agent 0
            risk = risk_matrix(out.final.plan, out.final.motion, batch.agent_boxes[..., :2],
                               torch.ones(scenes, n), batch.agent_mask, RiskConfig())  # fmt: skip
            row[f"{name}_threat_is_top_risk"] = (risk.argmax(-1) == 0).float().mean().item()
        rows.append(row)
    return rows


def _fmt(value: float) -> str:
    return "n/a" if value is None or (isinstance(value, float) and not math.isfinite(value)) else f"{value:.3f}"


def _cell(agg: dict, column: str) -> str:
    """mean, with the spread over seeds for the averaged columns."""
    mean = _fmt(agg["metrics"][column])
    if column.endswith("_avg") and len(agg["seeds"]) > 1:
        return f"{mean} ± {agg['metrics_std'][column]:.2f}"
    return mean


def markdown(result: dict) -> str:
    lines = [
        "# Module ablation (object mode)",
        "",
        f"Data: `{result['data']}` ({result['data_kind']}); {result['num_train_scenes']} training scenes, "
        f"{result['num_val_scenes']} held-out scenes ({result['num_val_samples']} evaluated samples); preset "
        f"`{result['preset']}`, {result['steps']} steps, batch {result['batch_size']}, lr {result['lr']}, "
        f"seeds {result['seeds']}.",
        "Cumulative convention (SparseDrive), GT command at test time; PRE with tau = 2 s, sigma = 5 m. "
        "Mean over seeds (± population std over seeds on the averaged columns); lower is better for every column. "
        "`gamead_rces_weight_0`: the trained GameAD models evaluated with RCES's consistency term switched off at "
        "test time (the history fusion stays).",
        "",
        "| variant | SPA | MRSA | RCES | " + " | ".join(COLUMNS) + " | final train loss |",
        "|---|---|---|---|" + "---|" * len(COLUMNS) + "---|",
    ]
    for name, agg in result["summary"].items():
        mods = agg["modules"]
        flags = " | ".join("on" if mods[k] else "off" for k in ("spa", "mrsa", "rces"))
        cells = " | ".join(_cell(agg, c) for c in COLUMNS)
        lines.append(f"| {name} | {flags} | {cells} | {_fmt(agg['final_loss_mean50'])} |")
    if result.get("dilution"):
        names = [k for k in result["dilution"][0] if k not in ("agents", "uniform") and "threat" not in k]
        lines += ["", "## Attention dilution with the trained models", "",
                  "Mass of the last planner layer's plan-to-agent attention on the head-on threat (agent 0), mean over "
                  f"the 18 plan modes and {result['dilution_scenes']} synthetic scenes.", "",
                  "| N | 1/N | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]  # fmt: skip
        for row in result["dilution"]:
            lines.append(
                f"| {row['agents']} | {row['uniform']:.3f} | " + " | ".join(_fmt(row[k]) for k in names) + " |"
            )
    lines += ["", result.get("note", "")]
    return "\n".join(lines) + "\n"


def summarise(records: list[dict]) -> dict:
    out: dict[str, dict] = {}
    for name in dict.fromkeys(r["variant"] for r in records):
        rs = [r for r in records if r["variant"] == name]
        out[name] = {
            "modules": rs[0]["modules"],
            "metrics": {c: float(np.mean([r["metrics"][c] for r in rs])) for c in COLUMNS},
            "metrics_std": {c: float(np.std([r["metrics"][c] for r in rs])) for c in COLUMNS},
            "final_loss_mean50": float(np.mean([r["final_loss_mean50"] for r in rs])),
            "seeds": [r["seed"] for r in rs],
        }
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="record store (world recorder output, or fake)")
    parser.add_argument("--data-kind", default="world", help="what the data is, for the table (world / fake)")
    parser.add_argument("--preset", default="tiny-object")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--lr", type=float, default=1e-3, help="peak learning rate (short runs of the tiny preset)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--val-frac", type=float, default=0.2, help="held-out share (without --train-scenes)")
    parser.add_argument(
        "--train-scenes",
        type=int,
        default=None,
        help="train on the first N sorted scenes, hold out every later one (read after training)",
    )
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--runs", default="runs/ablation", help="run directories (checkpoints, evals)")
    parser.add_argument("--out", default="results", help="writes OUT/ablation.json and OUT/ablation.md")
    parser.add_argument("--dilution-agents", type=int, nargs="*", default=[8, 16, 32, 64])
    parser.add_argument("--dilution-scenes", type=int, default=100)
    parser.add_argument(
        "--test-consistency-weights",
        type=float,
        nargs="*",
        default=[0.0],
        help="also evaluate GameAD with these RCES consistency weights at test time (diagnostic)",
    )
    parser.add_argument("--note", default="", help="a sentence for the markdown (what to read into it)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    base = get_config(args.preset).replace(
        train__steps=args.steps, train__batch_size=args.batch_size, train__lr=args.lr
    )
    train_scenes, _ = split_scenes(args.data, args.val_frac, args.train_scenes)
    runs = Path(args.runs)
    train_root = training_view(args.data, train_scenes, runs / "train_store")  # with training-only anchors
    for seed in args.seeds:  # phase 1: train every variant (a recorder may still be adding held-out scenes)
        for name in args.variants:
            seconds = train_variant(base, name, seed, train_root, runs)
            print(f"trained {name} seed {seed} ({seconds:.0f} s)", flush=True)
    train_again, val_scenes = split_scenes(args.data, args.val_frac, args.train_scenes)  # phase 2: evaluate
    if train_again != train_scenes:
        raise RuntimeError("ablation: the training scenes changed between the phases")
    records = []
    for seed in args.seeds:
        for name in args.variants:
            rec = eval_variant(base, name, seed, args.data, val_scenes, runs)
            print(f"{name} seed {seed}: " + ", ".join(f"{k}={rec['metrics'][k]:.3f}" for k in COLUMNS), flush=True)
            records.append(rec)
        if "gamead" in args.variants:
            for weight in args.test_consistency_weights:
                rec = eval_consistency_override(base, seed, args.data, val_scenes, runs, weight)
                print(f"{rec['variant']} seed {seed}: " + ", ".join(f"{k}={rec['metrics'][k]:.3f}" for k in COLUMNS))
                records.append(rec)
    dilution = []
    if args.dilution_agents and {"gamead", "baseline"} <= set(args.variants):
        pair = {n: runs / f"{n}-seed{args.seeds[0]}" for n in ("gamead", "baseline")}
        dilution = dilution_study(pair, args.dilution_agents, args.dilution_scenes, args.seeds[0])
    result = {
        "data": args.data,
        "data_kind": args.data_kind,
        "preset": args.preset,
        "steps": args.steps,
        "batch_size": args.batch_size,
        "lr": args.lr,
        "seeds": args.seeds,
        "num_train_scenes": len(train_scenes),
        "num_val_scenes": len(val_scenes),
        "num_val_samples": records[0]["num_samples"] if records else 0,
        "val_scenes": val_scenes,
        "config": base.to_dict(),
        "records": records,
        "summary": summarise(records),
        "dilution": dilution,
        "dilution_scenes": args.dilution_scenes,
        "note": args.note,
    }
    out = Path(args.out)
    write_json(result, out / "ablation.json")
    with atomic_open(out / "ablation.md", "w") as handle:
        handle.write(markdown(result))
    print(markdown(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
