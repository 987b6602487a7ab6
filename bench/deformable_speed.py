"""Benchmark: deformable aggregation time and peak memory against batch size.

Compares the fast path (`sample_multiview`: one embedding_bag gather over a channels-last FeatureTable) with the
naive path (`sample_per_camera`: one grid_sample per camera and level), both measured in this run on the same inputs,
and prints the naive / fast ratio. "fast" includes building the FeatureTable; "shared" reuses a prebuilt table, as
the 6 decoder layers of both heads do within one frame. Each (path, batch) case runs in its own subprocess so that
the peak resident memory it adds
(ru_maxrss after the run minus ru_maxrss once the inputs exist) belongs to that case alone; on CUDA the peak comes
from torch.cuda.max_memory_allocated instead.

    OMP_NUM_THREADS=1 .venv/bin/python bench/deformable_speed.py --batch-sizes 1 2 4 --queries 900
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import subprocess
import sys
import time

import torch


def _inputs(batch: int, queries: int, args: argparse.Namespace, device: str):
    from gamead.perception.deformable import project_points

    gen = torch.Generator().manual_seed(0)
    v, c, g, p = args.cameras, args.channels, args.groups, args.points
    h, w = args.height, args.width
    levels = [torch.randn(batch, v, c, h // s, w // s, generator=gen).to(device) for s in (4, 8, 16, 32)]
    lidar2img = _ring_rig(v, h, w).expand(batch, -1, -1, -1).contiguous().to(device)
    points = (torch.rand(batch, queries, p, 3, generator=gen) * 2 - 1) * torch.tensor([50.0, 50.0, 2.0])
    uv, valid = project_points(points.to(device), lidar2img, (h, w))
    weights = torch.rand(batch, v, queries, len(levels), p, g, generator=gen).to(device)
    weights = weights * valid[:, :, :, None, :, None]
    return levels, uv, weights


def _ring_rig(v: int, h: int, w: int) -> torch.Tensor:
    """lidar2img (V, 4, 4) of V pinhole cameras evenly spaced in yaw (a stand-in for the nuScenes ring)."""
    mats = []
    for i in range(v):
        yaw = 2 * math.pi * i / v
        c, s = math.cos(yaw), math.sin(yaw)
        ego2cam = torch.tensor([[s, -c, 0, 0], [0, 0, -1, 1.6], [c, s, 0, 0], [0, 0, 0, 1.0]])
        k = torch.tensor([[0.5 * w, 0, w / 2, 0], [0, 0.5 * w, h / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
        mats.append(k @ ego2cam)
    return torch.stack(mats)


def run_case(impl: str, batch: int, args: argparse.Namespace) -> dict:
    """Time `impl` at `batch` in this process; returns ms per iteration and peak extra memory in MiB."""
    from gamead.perception.deformable import FeatureTable, sample_multiview, sample_per_camera

    device = args.device
    levels, uv, weights = _inputs(batch, args.queries, args, device)
    if args.backward:
        levels = [lvl.requires_grad_() for lvl in levels]
        weights.requires_grad_()
    shared = FeatureTable.from_levels(levels) if impl == "shared" else None

    def fn(levels, uv, weights):
        if impl == "naive":
            return sample_per_camera(levels, uv, weights)
        table = shared if shared is not None else FeatureTable.from_levels(levels)
        return sample_multiview(table, uv, weights)

    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
        base_cuda = torch.cuda.memory_allocated()

    def step() -> None:
        out = fn(levels, uv, weights)
        if args.backward:
            out.sum().backward(retain_graph=shared is not None)
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    for _ in range(args.warmup):
        step()
    start = time.perf_counter()
    for _ in range(args.repeats):
        step()
    ms = (time.perf_counter() - start) / args.repeats * 1e3
    if device.startswith("cuda"):
        peak = (torch.cuda.max_memory_allocated() - base_cuda) / 2**20
    else:
        peak = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base) / 1024  # Linux: KiB
    return {"impl": impl, "batch": batch, "ms": ms, "peak_mib": peak}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--queries", type=int, default=900)
    parser.add_argument("--points", type=int, default=13)
    parser.add_argument("--cameras", type=int, default=6)
    parser.add_argument("--channels", type=int, default=256)
    parser.add_argument("--groups", type=int, default=8)
    parser.add_argument("--height", type=int, default=256)
    parser.add_argument("--width", type=int, default=704)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--backward", action="store_true", help="time forward + backward")
    parser.add_argument("--out", default="", help="write the results as JSON here (atomically)")
    parser.add_argument("--case", nargs=2, metavar=("IMPL", "BATCH"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.case:
        print(json.dumps(run_case(args.case[0], int(args.case[1]), args)))
        return 0

    from tqdm import tqdm

    passthrough = [a for a in (argv if argv is not None else sys.argv[1:]) if a != "--out"]
    if args.out:
        i = passthrough.index(args.out)
        passthrough = passthrough[:i] + passthrough[i + 1 :]
    results = []
    cases = [(impl, b) for b in args.batch_sizes for impl in ("naive", "fast", "shared")]
    for impl, b in tqdm(cases, desc="deformable bench"):
        cmd = [sys.executable, __file__, *passthrough, "--case", impl, str(b)]
        done = subprocess.run(cmd, capture_output=True, text=True, check=True)
        results.append(json.loads(done.stdout.strip().splitlines()[-1]))
    _print(results, args)
    if args.out:
        from gamead.io import write_json

        write_json({"args": {k: v for k, v in vars(args).items() if k != "case"}, "results": results}, args.out)
    return 0


def _print(results: list[dict], args: argparse.Namespace) -> None:
    print(
        f"deformable aggregation, device={args.device}, Q={args.queries}, V={args.cameras}, C={args.channels}, "
        f"P={args.points}, image {args.height}x{args.width}, 4 levels, backward={args.backward}, "
        f"threads={torch.get_num_threads()}"
    )
    head = ["batch", "naive ms", "fast ms", "shared ms", "naive/fast", "naive/shared", "naive MiB", "fast MiB"]
    print(" ".join(f"{h:>12}" for h in head))
    by = {(r["impl"], r["batch"]): r for r in results}
    for b in args.batch_sizes:
        n, f, s = by[("naive", b)], by[("fast", b)], by[("shared", b)]
        row = [b, n["ms"], f["ms"], s["ms"], n["ms"] / f["ms"], n["ms"] / s["ms"], n["peak_mib"], f["peak_mib"]]
        print(" ".join(f"{x:>12}" if isinstance(x, int) else f"{x:>12.2f}" for x in row))


if __name__ == "__main__":
    sys.exit(main())
