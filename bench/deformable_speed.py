"""Benchmark: deformable aggregation time and peak memory against batch size.

Compares the fast path (`sample_multiview`: one embedding_bag gather over a channels-last FeatureTable) with the
naive path (`sample_per_camera`: one grid_sample per camera and level), all measured in this run on the same inputs
with their repeats interleaved, and prints the naive / fast ratio of the minimum times. "fast" includes building the
FeatureTable from (B, V, C, H, W) levels (one copy per level); "inplace" builds it from the same levels stored
channels-last, as the FPN emits them when the backbone runs channels_last (no copy); "shared" reuses a prebuilt
(copied) table, as the 6 decoder layers of both heads do within one frame.

Peak memory: each (path, batch) step runs once in its own subprocess (glibc's mmap threshold fixed, so freed blocks
leave the resident set), and the peak resident memory it adds (VmHWM after the step, reset just before it, minus the
resident size once the inputs exist) is reported; on CUDA it comes from torch.cuda.max_memory_allocated instead.
(ru_maxrss would not do: a child inherits the parent's peak across fork and exec.)

    OMP_NUM_THREADS=1 .venv/bin/python bench/deformable_speed.py --batch-sizes 1 2 4 --queries 900
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable

import torch

from gamead.perception.deformable import DeformableConfig

IMPLS = ("naive", "fast", "inplace", "shared")


def _inputs(batch: int, queries: int, args: argparse.Namespace, device: str):
    from gamead.perception.deformable import project_points

    gen = torch.Generator().manual_seed(0)
    v, c, g, p = args.cameras, args.channels, args.groups, args.points
    h, w = args.height, args.width
    # filled in place, so that making the inputs peaks no higher than holding them (see peak_memory)
    levels = [torch.empty(batch, v, c, h // s, w // s).normal_(generator=gen).to(device) for s in (4, 8, 16, 32)]
    lidar2img = _ring_rig(v, h, w).expand(batch, -1, -1, -1).contiguous().to(device)
    points = (torch.rand(batch, queries, p, 3, generator=gen) * 2 - 1) * torch.tensor([50.0, 50.0, 2.0])
    uv, valid = project_points(points.to(device), lidar2img, (h, w))
    weights = torch.empty(batch, v, queries, len(levels), p, g).uniform_(generator=gen).to(device)
    weights.mul_(valid[:, :, :, None, :, None])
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


def _runner(impl: str, batch: int, args: argparse.Namespace) -> Callable[[], None]:
    """A closure running one forward (and backward) of `impl` at `batch` on fixed inputs."""
    from gamead.perception.deformable import FeatureTable, sample_multiview, sample_per_camera

    device = args.device
    levels, uv, weights = _inputs(batch, args.queries, args, device)
    if impl == "inplace":  # the same values, stored channels-last (B, V, H, W, C) in memory
        levels = [lvl.permute(0, 1, 3, 4, 2).contiguous().permute(0, 1, 4, 2, 3) for lvl in levels]
    if args.backward:
        levels = [lvl.requires_grad_() for lvl in levels]
        weights.requires_grad_()
    # built once, as in the model; its backward (into the levels) still runs every step
    shared = FeatureTable.from_levels(levels, args.groups) if impl == "shared" else None

    def step() -> None:
        if impl == "naive":
            out = sample_per_camera(levels, uv, weights)
        else:
            table = shared if shared is not None else FeatureTable.from_levels(levels, args.groups)
            out = sample_multiview(table, uv, weights, args.max_elements)
        if args.backward:
            out.sum().backward(retain_graph=shared is not None)
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    return step


def peak_memory(impl: str, batch: int, args: argparse.Namespace) -> float:
    """MiB one step of `impl` adds on top of its inputs (run alone in a fresh process)."""
    step = _runner(impl, batch, args)
    if args.device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        step()
        return (torch.cuda.max_memory_allocated() - base) / 2**20
    base = _status_mib("VmRSS")
    _reset_peak()
    step()
    return max(0.0, _status_mib("VmHWM") - base)


def _status_mib(field: str) -> float:
    """A size field of /proc/self/status (VmRSS: resident now; VmHWM: peak resident of this process image)."""
    with open("/proc/self/status") as handle:
        for line in handle:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024  # kB
    raise RuntimeError(f"/proc/self/status has no {field}")


def _reset_peak() -> None:
    """Reset VmHWM to the current resident size (Linux clear_refs "5"), so the peak counts only what follows."""
    try:
        with open("/proc/self/clear_refs", "w") as handle:
            handle.write("5")
    except OSError:
        pass  # then VmHWM also includes making the inputs, which are filled in place to keep that low


def time_all(batch: int, args: argparse.Namespace) -> dict[str, list[float]]:
    """Milliseconds per step of every path at `batch`, the paths interleaved repeat by repeat so that load from
    other processes hits them alike."""
    steps = {impl: _runner(impl, batch, args) for impl in IMPLS}
    for step in steps.values():
        for _ in range(args.warmup):
            step()
    times: dict[str, list[float]] = {impl: [] for impl in IMPLS}
    for _ in range(args.repeats):
        for impl, step in steps.items():
            start = time.perf_counter()
            step()
            times[impl].append((time.perf_counter() - start) * 1e3)
    return times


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
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument(
        "--max-elements",
        type=int,
        default=DeformableConfig.max_elements,
        help="the fast paths' chunk bound (default: DeformableConfig.max_elements, no chunking)",
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--backward", action="store_true", help="time forward + backward")
    parser.add_argument("--out", default="", help="write the results as JSON here (atomically)")
    parser.add_argument(
        "--memory-paths",
        nargs="*",
        choices=IMPLS,
        default=list(IMPLS),
        help="the paths whose peak memory is measured (one subprocess each; default: all); the others "
        "report n/a (the CPU dry run of device_check.sh measures one, to exercise the subprocess)",
    )
    parser.add_argument("--memory-case", nargs=2, metavar=("IMPL", "BATCH"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.memory_case:
        print(json.dumps({"peak_mib": peak_memory(args.memory_case[0], int(args.memory_case[1]), args)}))
        return 0

    from tqdm import tqdm

    passthrough = _without_out(argv if argv is not None else sys.argv[1:])
    results = []
    for b in tqdm(args.batch_sizes, desc="deformable bench"):
        times = time_all(b, args)
        for impl in IMPLS:
            peak = _measured_peak(passthrough, impl, b) if impl in args.memory_paths else None  # None: not measured
            ms = times[impl]
            results.append({"impl": impl, "batch": b, "ms_min": min(ms), "ms_median": statistics.median(ms),
                            "ms_all": ms, "peak_mib": peak})  # fmt: skip
    _print(results, args)
    if args.out:
        from gamead.io import checkout_commit, write_json

        provenance = {"commit": checkout_commit(__file__), "command": " ".join(["python", *sys.argv]),
                      "load_average": os.getloadavg(), "threads": torch.get_num_threads()}  # fmt: skip
        settings = {k: v for k, v in vars(args).items() if k != "memory_case"}
        write_json({**provenance, "args": settings, "results": results}, args.out)
    return 0


def _measured_peak(passthrough: list[str], impl: str, batch: int) -> float:
    """Peak MiB one `impl` step at `batch` adds, measured in a fresh subprocess (see the module)."""
    cmd = [sys.executable, __file__, *passthrough, "--memory-case", impl, str(batch)]
    # a fixed mmap threshold makes glibc hand big freed blocks back at once, so RSS follows live memory
    env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="65536")
    done = subprocess.run(cmd, capture_output=True, text=True, check=True, env=env)
    return float(json.loads(done.stdout.strip().splitlines()[-1])["peak_mib"])


def _without_out(argv: list[str]) -> list[str]:
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == "--out":
            skip = True
        elif not a.startswith("--out="):
            out.append(a)
    return out


def _print(results: list[dict], args: argparse.Namespace) -> None:
    print(
        f"deformable aggregation, device={args.device}, Q={args.queries}, V={args.cameras}, C={args.channels}, "
        f"P={args.points}, image {args.height}x{args.width}, 4 levels, backward={args.backward}, "
        f"threads={torch.get_num_threads()}, {args.repeats} interleaved repeats (min / median ms)"
    )
    others = IMPLS[1:]
    head = ["batch", *(f"{i} ms" for i in IMPLS), *(f"naive/{i}" for i in others), *(f"{i} MiB" for i in IMPLS)]
    print(" ".join(f"{h:>14}" for h in head))
    by = {(r["impl"], r["batch"]): r for r in results}
    for b in args.batch_sizes:
        row = {impl: by[(impl, b)] for impl in IMPLS}
        naive = row["naive"]["ms_min"]
        cells = [
            str(b),
            *(f"{row[i]['ms_min']:.0f}/{row[i]['ms_median']:.0f}" for i in IMPLS),
            *(f"{naive / row[i]['ms_min']:.2f}" for i in others),
            *(f"{row[i]['peak_mib']:.0f}" if row[i]["peak_mib"] is not None else "n/a" for i in IMPLS),
        ]
        print(" ".join(f"{c:>14}" for c in cells))
    print("ratios use the minimum over repeats (least disturbed by other load); MiB = peak added by one step")


if __name__ == "__main__":
    sys.exit(main())
