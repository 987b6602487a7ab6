"""Benchmark: where a camera-mode training step spends its time, GameAD beside its baseline in the same run.

One training step of a camera preset (gamead.train._step: forward under autocast, losses, backward, gradient clipping,
AdamW) is split into its parts by forward hooks, each part's time exclusive of the parts nested in it:

    data       reading the frames from a record store and collating them (with --data; JPEG decoding is most of it)
    backbone   the ResNet trunk           fpn        the FPN neck
    deformable every DeformableAggregation (sampling the FeatureTable), in both heads
    det head   the rest of the detection head (attention, FFN, refinement)     map head   the same for the map head
    rta        topology anchoring (GameAD only)   planner    the motion planner (stage 2)
    forward other   the rest of the forward (the FeatureTable build, token projections)
    losses     compute_losses     backward + step   backward, clipping and the optimizer step

The baseline is the same preset with every GameAD module off, timed in the same run, interleaved step by step; the
script prints ms per step for each part, its share, samples/s and the GameAD / baseline ratio. Without --data it
uses random frames (gamead.testing.fakes) at the preset's input size, and `data` is not measured.

    OMP_NUM_THREADS=1 .venv/bin/python bench/camera_profile.py [--preset tiny-camera] [--stage 1] [--batch 2]
        [--steps 8] [--warmup 2] [--data STORE] [--threads 1] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gamead.io import write_json
from gamead.perception.deformable import DeformableAggregation

PARTS = ("data", "backbone", "fpn", "deformable", "det head", "map head", "rta", "planner", "forward other", "losses",
         "backward + step")  # fmt: skip


def category(path: str, module: torch.nn.Module) -> str | None:
    """The profile part a module's forward counts to (None: its parent's part)."""
    if isinstance(module, DeformableAggregation):
        return "deformable"
    for prefix, name in (("encoder.image_encoder.backbone", "backbone"), ("encoder.image_encoder.neck", "fpn"),
                         ("encoder.detection", "det head"), ("encoder.online_map", "map head"),
                         ("encoder.rta", "rta"), ("planner", "planner")):  # fmt: skip
        if path == prefix or path.startswith(prefix + "."):
            return name
    return None


class PartTimer:
    """Forward hooks that add each part's wall time, exclusive of the other parts nested in it, to `seconds`.
    `part_of(path, module)` names a module's part (None: its parent's)."""

    def __init__(self, model: torch.nn.Module, part_of: Callable[[str, torch.nn.Module], str | None] = category):
        self.seconds: dict[str, float] = defaultdict(float)
        self._stack: list[tuple[str, float]] = []
        self._handles = []
        parents = {"": None}
        for path, module in model.named_modules():
            part = part_of(path, module)
            parent = parents.get(path.rpartition(".")[0]) if path else None
            parents[path] = part or parent
            if part is not None and part != parent:  # the top module of a part's region
                self._handles.append(module.register_forward_pre_hook(self._enter(part)))
                self._handles.append(module.register_forward_hook(self._leave(part)))

    def _enter(self, part: str) -> Callable:
        def hook(module: torch.nn.Module, args: Any) -> None:
            self._stack.append((part, time.perf_counter()))

        return hook

    def _leave(self, part: str) -> Callable:
        def hook(module: torch.nn.Module, args: Any, output: Any) -> None:
            name, start = self._stack.pop()
            elapsed = time.perf_counter() - start
            self.seconds[name] += elapsed
            if self._stack:  # the enclosing part does not count this time again
                self.seconds[self._stack[-1][0]] -= elapsed

        return hook


def profile(args: argparse.Namespace) -> dict[str, Any]:
    from gamead.config import get_config
    from gamead.device import autocast
    from gamead.losses import compute_losses
    from gamead.model import build_model, place_model
    from gamead.types import collate

    torch.set_num_threads(args.threads)
    cfg = get_config(args.preset).replace(camera__stage=args.stage, train__batch_size=args.batch)
    variants = {"gamead": cfg, "baseline": cfg.replace(modules=cfg.modules.baseline())}
    frames = _frames(args, cfg)
    runs = {}
    for name, c in variants.items():
        torch.manual_seed(0)
        model = place_model(build_model(c), c, "cpu").train()
        optimizer = torch.optim.AdamW(model.parameter_groups(c.train.lr), lr=c.train.lr)
        runs[name] = {"cfg": c, "model": model, "optimizer": optimizer, "timer": PartTimer(model),
                      "memory": model.empty_memory(args.batch, "cpu"), "step_s": []}  # fmt: skip
    for step in range(args.warmup + args.steps):
        timed = step >= args.warmup
        for run in runs.values():  # interleaved: a load change hits both variants alike
            timer, model, c = run["timer"], run["model"], run["cfg"]
            if not timed:
                timer.seconds.clear()
            start = time.perf_counter()
            loaded = frames(step)
            batch = collate(loaded[0]) if loaded[1] else loaded[0]
            t_data = time.perf_counter()
            forward_before = sum(timer.seconds.values())
            with autocast("cpu", c.train.amp):
                out, memory = model(batch, run["memory"])
                t_forward = time.perf_counter()
                terms = compute_losses(out, batch, c)
            t_losses = time.perf_counter()
            run["optimizer"].zero_grad(set_to_none=True)
            terms.total.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), c.train.grad_clip)
            run["optimizer"].step()
            run["memory"] = memory.detach()
            end = time.perf_counter()
            if timed:
                hooked = sum(timer.seconds.values()) - forward_before
                timer.seconds["data"] += t_data - start if loaded[1] else 0.0
                timer.seconds["forward other"] += (t_forward - t_data) - hooked
                timer.seconds["losses"] += t_losses - t_forward
                timer.seconds["backward + step"] += end - t_losses
                run["step_s"].append(end - start)
    result: dict[str, Any] = {
        "preset": args.preset, "stage": args.stage, "batch": args.batch, "steps": args.steps, "threads": args.threads,
        "data": args.data or "random frames", "variants": {},
    }  # fmt: skip
    for name, run in runs.items():
        per_step = {part: run["timer"].seconds.get(part, 0.0) / args.steps for part in PARTS}
        median = float(np.median(run["step_s"]))
        result["variants"][name] = {"parts_s": per_step, "step_s_median": median,
                                    "samples_per_s": args.batch / median}  # fmt: skip
    g, b = result["variants"]["gamead"], result["variants"]["baseline"]
    result["ratio"] = g["step_s_median"] / b["step_s_median"]
    return result


def _frames(args: argparse.Namespace, cfg: Any) -> Callable[[int], tuple[Any, bool]]:
    """step -> (a batch, False) of random frames, or (the frames to collate, True) read from --data in time order."""
    from gamead.types import collate

    if args.data is None:
        from gamead.testing.fakes import random_scene

        rng = np.random.default_rng(0)
        size = (cfg.camera.image_height, cfg.camera.image_width)
        scenes = [random_scene(rng, f"s{i}", 4, cameras=True, image_size=size) for i in range(args.batch)]
        batches = []
        for t in range(4):
            batch = collate([scene[t] for scene in scenes])
            batch.is_first[:] = t == 0
            batches.append(batch)
        return lambda step: (batches[step % len(batches)], False)
    from gamead.data.loader import FrameDataset

    dataset = FrameDataset(args.data, cameras=True)
    if not len(dataset):
        raise SystemExit(f"bench/camera_profile.py: --data {args.data}: the store holds no frames")
    return lambda step: ([dataset[(step * args.batch + k) % len(dataset)] for k in range(args.batch)], True)


def table(result: dict[str, Any]) -> str:
    g, b = result["variants"]["gamead"], result["variants"]["baseline"]
    head = (
        f"camera training step: {result['preset']} stage {result['stage']}, batch {result['batch']}, "
        f"{result['steps']} timed steps, {result['threads']} thread(s), {result['data']}"
    )
    lines = [head, f"{'part':<16}{'GameAD ms':>11}{'share':>8}{'baseline ms':>13}{'share':>8}"]
    g_total, b_total = sum(g["parts_s"].values()), sum(b["parts_s"].values())
    for part in PARTS:
        gs, bs = g["parts_s"][part], b["parts_s"][part]
        shares = f"{1e3 * gs:>11.1f}{100 * gs / g_total:>7.1f}%{1e3 * bs:>13.1f}{100 * bs / b_total:>7.1f}%"
        lines.append(f"{part:<16}{shares}")
    lines.append(f"{'step (median)':<16}{1e3 * g['step_s_median']:>11.1f}{'':>8}{1e3 * b['step_s_median']:>13.1f}")
    lines.append(f"samples/s: GameAD {g['samples_per_s']:.2f}, baseline {b['samples_per_s']:.2f}; "
                 f"GameAD / baseline step time {result['ratio']:.3f}")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="tiny-camera")
    p.add_argument("--stage", type=int, choices=[1, 2], default=1)
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--steps", type=int, default=8)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--data", default=None, help="a record store with cameras (else random frames)")
    p.add_argument("--json", default=None, help="also write the numbers here")
    args = p.parse_args(argv)
    if args.steps < 1 or args.batch < 1:
        print("bench/camera_profile.py: --steps and --batch must be >= 1", file=sys.stderr)
        return 2
    result = profile(args)
    print(table(result))
    if args.json:
        write_json(result, Path(args.json))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
