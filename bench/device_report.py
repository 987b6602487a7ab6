"""bench/device_check.sh's helper: the camera-mode training loop on random data, and the results/gpu.md report.

    python bench/device_report.py train-loop --preset paper-camera --steps 50 --device cuda --json train.json
    python bench/device_report.py report --parts DIR --out results/gpu.md

`train-loop` builds the preset's model as `gamead train` does (gamead.model.place_model, the AdamW parameter groups,
train._step with its autocast and gradient clipping, torch.compile with --compile) and runs it on random camera
frames at the preset's input size (gamead.testing.fakes.random_scene with cameras; the memory carried from step to
step, a scene start every `--scene-length` steps). No data loader, so the steps/s are the model's. It reports the
steps/s over the steps after `--warmup` untimed ones and, on CUDA, the peak allocated memory.

`report` gathers the JSON each part of device_check.sh wrote (model_latency*.json, deformable*.json, train*.json and
env.json) into one markdown file, written atomically: device, torch, commit, every number, the GameAD / baseline
ratios and whether the paper preset meets the >= 15 FPS goal at batch 1 (issue 14).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

FPS_GOAL = 15.0
"""Issue 14: the paper preset at batch 1 on one H100 (the paper: 5.2 FPS on an A100)."""


def train_loop(args: argparse.Namespace) -> dict[str, Any]:
    """Steps/s and peak memory of `args.steps` training steps of `args.preset` (see the module docstring)."""
    from model_latency import smoke_config

    from gamead import train as train_mod
    from gamead.config import get_config
    from gamead.device import compile_model, is_cuda
    from gamead.model import build_model, place_model
    from gamead.testing.fakes import random_scene
    from gamead.types import collate

    cfg = get_config(args.preset)
    cfg = smoke_config(cfg) if args.smoke else cfg
    cfg = cfg.replace(train__batch_size=args.batch, train__steps=args.steps, train__compile=args.compile)
    torch.manual_seed(0)
    model = place_model(build_model(cfg), cfg, args.device)
    tc = cfg.train
    optimizer = torch.optim.AdamW(model.parameter_groups(tc.lr), lr=tc.lr, weight_decay=tc.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: 1.0)
    net = compile_model(model, args.device, tc.compile)
    size = (cfg.camera.image_height, cfg.camera.image_width)
    rng = np.random.default_rng(0)
    scenes = [random_scene(rng, f"s{i}", args.scene_length, cameras=True, image_size=size) for i in range(args.batch)]
    batches = []
    for t in range(args.scene_length):
        batch = collate([scene[t] for scene in scenes])
        batch.is_first[:] = t == 0
        batches.append(batch.to(args.device))
    memory, dist = model.empty_memory(args.batch, args.device), train_mod.Dist(device=args.device)
    model.train()
    sync = torch.cuda.synchronize if is_cuda(args.device) else (lambda: None)
    losses, start = [], time.perf_counter()
    for step in range(args.steps):
        if step == args.warmup:
            sync()
            if is_cuda(args.device):
                torch.cuda.reset_peak_memory_stats()
            start = time.perf_counter()
        terms, memory = train_mod._step(net, optimizer, scheduler, cfg, batches[step % len(batches)], memory, dist)
        losses.append(terms["total"])
    sync()
    timed = args.steps - args.warmup
    seconds = time.perf_counter() - start
    return {
        "preset": args.preset + (" (smoke size)" if args.smoke else ""),
        "device": args.device,
        "batch": args.batch,
        "steps": args.steps,
        "warmup": args.warmup,
        "compile": args.compile,
        "amp": tc.amp and is_cuda(args.device),
        "steps_per_s": timed / seconds if timed > 0 else float("nan"),
        "peak_mib": torch.cuda.max_memory_allocated() / 2**20 if is_cuda(args.device) else float("nan"),
        "first_loss": losses[0],
        "last_loss": losses[-1],
        "finite": bool(np.isfinite(losses).all()),
    }


# --- the report -----------------------------------------------------------------------------------------------------


def _num(value: Any, digits: int) -> str:
    """A number with `digits` decimals; "n/a" for a value not measured (NaN is written to JSON as null)."""
    if value is None or (isinstance(value, float) and value != value):
        return "n/a"
    return f"{value:.{digits}f}"


def _load(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def report(parts: Path) -> str:
    """The markdown of results/gpu.md from the part files in `parts` (a part that failed or timed out is named)."""
    env = _load(parts / "env.json") or {}
    lines = [
        "# GPU check (bench/device_check.sh)",
        "",
        f"Device: {env.get('device', '?')}; torch {env.get('torch', '?')}; CUDA {env.get('cuda', '?')}; "
        f"commit {env.get('commit', '?')}{' (with uncommitted changes)' if env.get('dirty') else ''}; "
        f"{env.get('date', '?')}. Written by the script; numbers from one run.",
        "",
    ]
    lines += _latency_section(parts)
    lines += _deformable_section(parts)
    lines += _train_section(parts)
    status = _load(parts / "status.json") or {}
    failed = {k: v for k, v in status.items() if v != 0}
    lines += ["## Parts", ""]
    lines += [f"- {name}: {'ok' if rc == 0 else f'FAILED (exit {rc}; 124 = timed out)'}" for name, rc in status.items()]
    if failed:
        lines += ["", "Logs of failed parts are in the script's output."]
    return "\n".join(lines) + "\n"


def _latency_section(parts: Path) -> list[str]:
    out = ["## Model latency (bench/model_latency.py, batch 1, 6 cameras)", ""]
    out += ["| preset | compile | GameAD FPS | baseline FPS | GameAD / baseline latency | GameAD peak MiB | "
            "baseline peak MiB | >= 15 FPS goal |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    rows = 0
    for path in sorted(parts.glob("model_latency*.json")):
        for r in _load(path) or []:
            goal = ""
            if r["preset"] == "paper-camera":
                goal = "met" if r["fps"]["gamead"] >= FPS_GOAL else "not met"
            out.append(
                f"| {r['preset']} | {r['compile']} | {r['fps']['gamead']:.2f} | {r['fps']['baseline']:.2f} | "
                f"{r['ratio_of_medians']:.3f} | {_num(r['peak_mib']['gamead'], 0)} | "
                f"{_num(r['peak_mib']['baseline'], 0)} | {goal} |"
            )
            rows += 1
    if not rows:
        out.append("| (no results: the part failed or was skipped) | | | | | | | |")
    out += ["", "On CUDA: bf16 autocast and a channels_last backbone; FPS = 1 / median forward time over the script's "
            "repeats (20 on CUDA).", ""]  # fmt: skip
    return out


_DEFORMABLE_PATHS = ("naive", "fast", "inplace", "shared")


def _deformable_section(parts: Path) -> list[str]:
    out = ["## Deformable aggregation (bench/deformable_speed.py; Q = 900 on CUDA, 16 in the dry run)", ""]
    others = _DEFORMABLE_PATHS[1:]
    head = ["pass", "batch", *(f"{i} ms" for i in _DEFORMABLE_PATHS), *(f"naive / {i}" for i in others),
            *(f"{i} MiB" for i in _DEFORMABLE_PATHS)]  # fmt: skip
    out += ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    found = False
    for path in sorted(parts.glob("deformable*.json")):
        data = _load(path)
        if not data:
            continue
        found = True
        by = {(r["impl"], r["batch"]): r for r in data["results"]}
        kind = "forward + backward" if data["args"]["backward"] else "forward"
        for b in data["args"]["batch_sizes"]:
            row = {i: by.get((i, b)) for i in _DEFORMABLE_PATHS}  # a path the run did not have: "-"
            naive = row["naive"]["ms_min"]
            cells = [kind, str(b)]
            cells += [f"{r['ms_min']:.2f}" if r else "-" for r in row.values()]
            cells += [f"{naive / row[i]['ms_min']:.2f}" if row[i] else "-" for i in others]
            cells += [_num(r["peak_mib"], 0) if r else "-" for r in row.values()]
            out.append("| " + " | ".join(cells) + " |")
    if not found:
        out.append("| (no results: the part failed or was skipped) |" + " |" * (len(head) - 1))
    out += ["", "ms = minimum over repeats; MiB = peak allocated by one step on top of its inputs. fast builds the "
            "table from NCHW levels (a copy), inplace from channels-last levels (no copy), shared reuses a table.",
            ""]  # fmt: skip
    return out


def _train_section(parts: Path) -> list[str]:
    out = ["## Training loop (bench/device_report.py train-loop, random camera frames)", ""]
    out += ["| preset | batch | steps (warm-up) | compile | steps/s | peak MiB | loss first -> last |",
            "| --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    found = False
    for path in sorted(parts.glob("train*.json")):
        r = _load(path)
        if not r:
            continue
        found = True
        out.append(
            f"| {r['preset']} | {r['batch']} | {r['steps']} ({r['warmup']}) | {r['compile']} | "
            f"{_num(r['steps_per_s'], 2)} | {_num(r['peak_mib'], 0)} | {r['first_loss']:.3f} -> {r['last_loss']:.3f}"
            f"{'' if r['finite'] else ' (NON-FINITE)'} |"
        )
    if not found:
        out.append("| (no results: the part failed or was skipped) | | | | | | |")
    return out + [""]


def write_atomic(text: str, path: Path) -> None:
    """Write `text` to `path` through a temporary file and a rename (a reader never sees half a report)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    loop = sub.add_parser("train-loop", help="steps/s and peak memory of the training step on random frames")
    loop.add_argument("--preset", default="paper-camera")
    loop.add_argument("--steps", type=int, default=50)
    loop.add_argument("--warmup", type=int, default=5, help="untimed first steps (compilation, cuDNN autotuning)")
    loop.add_argument("--batch", type=int, default=1)
    loop.add_argument("--scene-length", type=int, default=4, help="random frames per scene (a scene start after)")
    loop.add_argument("--device", default="cuda")
    loop.add_argument("--compile", action="store_true")
    loop.add_argument("--smoke", action="store_true", help="the preset at model_latency's smoke size (CPU dry run)")
    loop.add_argument("--json", default="")
    rep = sub.add_parser("report", help="gather the parts' JSON into the markdown report")
    rep.add_argument("--parts", required=True, help="folder of the parts' JSON files")
    rep.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    if args.command == "report":
        write_atomic(report(Path(args.parts)), Path(args.out))
        print(f"wrote {args.out}")
        return 0
    if args.warmup >= args.steps:
        parser.error(f"--warmup {args.warmup}: must be below --steps {args.steps}")
    result = train_loop(args)
    print(json.dumps(result))
    if args.json:
        write_atomic(json.dumps(result, indent=2), Path(args.json))
    return 0


if __name__ == "__main__":
    sys.exit(main())
