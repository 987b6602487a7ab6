"""onnxruntime against eager PyTorch at batch 1: seconds per frame of an exported model and of the model it came from.

For each preset (default: tiny-object, paper-object, tiny-camera, paper-camera; camera presets end to end, stage 2)
the model is built from seed 0, exported with `gamead.export.export_model` (which checks onnxruntime against PyTorch
on its example episode), and both then plan the same frames of that world episode (a city scene, cameras rendered at
the preset's size), each with its own memory carried from an earlier frame. Forwards alternate between the two (who
goes first alternates too), so that machine load hits both alike; each is timed from Batch to Outputs, host-side
conversions included. Printed per preset: median seconds per frame of each, the ratio PyTorch / onnxruntime of the
medians (> 1: onnxruntime is faster) and the median of the paired ratios. Both run with the same number of threads
(--threads, default torch's current setting).

    OMP_NUM_THREADS=1 .venv/bin/python bench/export_speed.py --threads 1 --repeats 10
    .venv/bin/python bench/export_speed.py --presets tiny-object tiny-camera --json out.json
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from gamead.config import get_config
from gamead.export import ExportConfig, example_batches, example_frames, export_model
from gamead.io import write_json
from gamead.model import build_model
from gamead.onnx_runtime import OnnxModel

PRESETS = ("tiny-object", "paper-object", "tiny-camera", "paper-camera")


def _timed(call: Any, batch: Any, memory: Any) -> float:
    start = time.perf_counter()
    with torch.no_grad():
        call(batch, memory)
    return time.perf_counter() - start


def measure(preset: str, repeats: int, threads: int, root: Path) -> dict[str, Any]:
    """Median seconds per frame of PyTorch and onnxruntime on one preset, and their ratios."""
    cfg = get_config(preset)
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    export = ExportConfig(check_frames=3)
    out = root / f"{preset}.onnx"
    start = time.perf_counter()
    check = export_model(model, cfg, out, export)
    export_seconds = time.perf_counter() - start
    runtime = OnnxModel(out, threads=threads)
    batches = example_batches(example_frames(cfg, export, 3), 1)
    with torch.no_grad():
        _, eager_memory = model(batches[0])
    _, onnx_memory = runtime(batches[0])
    eager, onnx = [], []
    for i in range(repeats + 1):  # the first pair warms both up
        batch = batches[1 + i % 2]
        pair = [(eager, model, eager_memory), (onnx, runtime, onnx_memory)]
        for times, call, memory in pair if i % 2 == 0 else pair[::-1]:
            seconds = _timed(call, batch, memory)
            if i:
                times.append(seconds)
    paired = [e / o for e, o in zip(eager, onnx, strict=True)]
    return {
        "preset": preset,
        "pytorch_s": statistics.median(eager),
        "onnxruntime_s": statistics.median(onnx),
        "ratio": statistics.median(eager) / statistics.median(onnx),
        "paired_ratio": statistics.median(paired),
        "max_diff_plan": check.get("plan"),
        "export_s": export_seconds,
        "megabytes": out.stat().st_size / 1e6,
        "repeats": repeats,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=list(PRESETS))
    parser.add_argument("--repeats", type=int, default=10, help="timed forwards of each per preset")
    parser.add_argument("--threads", type=int, default=None, help="threads of both (default: torch's current)")
    parser.add_argument("--json", default=None, help="also write the rows here")
    args = parser.parse_args()
    threads = args.threads or torch.get_num_threads()
    torch.set_num_threads(threads)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for preset in args.presets:
            rows.append(measure(preset, args.repeats, threads, Path(tmp)))
            r = rows[-1]
            print(f"{preset:13s} pytorch {r['pytorch_s'] * 1e3:9.1f} ms  onnxruntime {r['onnxruntime_s'] * 1e3:9.1f} ms"
                  f"  ratio {r['ratio']:5.2f} (paired {r['paired_ratio']:5.2f})  {r['megabytes']:7.1f} MB"
                  f"  max|diff| plan {r['max_diff_plan']:.1e}", flush=True)  # fmt: skip
    print(f"threads {threads}; ratio = PyTorch / onnxruntime seconds per frame at batch 1 (> 1: onnxruntime faster)")
    if args.json:
        write_json({"threads": threads, "rows": rows, "commit": _commit(), "command": " ".join(sys.argv),
                    "load_average": os.getloadavg(), "cpus": os.cpu_count()}, args.json)  # fmt: skip


def _commit() -> str:
    """The checkout's commit (with "+dirty" when it has changes), or "unknown" outside git."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True)
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


if __name__ == "__main__":
    main()
