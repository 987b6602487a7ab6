"""Whole camera-mode model latency: frames per second of the tiny and paper presets, and GameAD / baseline.

For each preset (tiny-camera, paper-camera) two models are built from the same config: GameAD (SPA, MRSA, RCES, RTA
on) and the SparseDrive baseline (every GameAD module off). Both get the same random 6-camera frame at the preset's
input size (batch 1, inference: eval mode, no_grad), with memory from one earlier frame so that the instance banks,
the temporal attention and RCES have history. Forwards alternate between the two models (who goes first alternates
too) so that machine load hits both alike. Printed per preset: median and best seconds per frame, FPS (1 / median),
the ratio of the medians and the median of the paired ratios. The paper's numbers (5.2 FPS for GameAD vs 9.0 FPS
for SparseDrive-S) are on an A100, not comparable with a CPU.

On CUDA (`--device cuda`) the models are placed as training places them (gamead.model.place_model: channels_last
backbone unless --no-channels-last), run under bf16 autocast unless --no-amp (gamead.device.autocast), optionally
through torch.compile (--compile; the warm-up then includes the compilation), every forward is timed to a
torch.cuda.synchronize, and the peak allocated memory of each model's forwards is reported. bench/device_check.sh
runs it that way.

    OMP_NUM_THREADS=2 .venv/bin/python bench/model_latency.py --repeats 5
    .venv/bin/python bench/model_latency.py --presets tiny-camera --repeats 10 --json out.json
    python bench/model_latency.py --device cuda --presets paper-camera --repeats 20 --compile
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from typing import Any

import numpy as np
import torch

from gamead.config import ExperimentConfig, get_config
from gamead.device import autocast, is_cuda
from gamead.io import write_json
from gamead.model import build_model, place_model
from gamead.types import Batch, CameraSet, collate, empty_frame
from gamead.world.cameras import nuscenes_rig


def frame_batch(cfg: ExperimentConfig, t: int) -> Batch:
    """Random images on the nuScenes rig (cameras.nuscenes_rig) at the preset's input size, keyframe t of one scene."""
    rng = np.random.default_rng(t)
    rig = nuscenes_rig(cfg.camera.image_width, cfg.camera.image_height)
    images = rng.integers(0, 256, (len(rig), cfg.camera.image_height, cfg.camera.image_width, 3), dtype=np.uint8)
    frame = empty_frame("bench", t, timestamp=0.5 * t)
    frame.cameras = CameraSet(
        images=images,
        intrinsics=np.stack([c.intrinsics() for c in rig]),
        sensor2ego=np.stack([c.sensor2ego() for c in rig]),
        names=tuple(c.name for c in rig),
    )
    frame.ego_pose = np.array([5.0 * t, 0.0, 0.0])
    batch = collate([frame])
    batch.is_first[:] = t == 0
    return batch


@dataclasses.dataclass(frozen=True)
class RunOptions:
    """How the models run. Attributes: device ("cpu", "cuda"); amp: bf16 autocast (CUDA only); compile:
    torch.compile each model; channels_last: camera.backbone.channels_last (CUDA only); warmup: untimed forwards."""

    device: str = "cpu"
    amp: bool = True
    compile: bool = False
    channels_last: bool = True
    warmup: int = 1


def prepared(model: torch.nn.Module, cfg: ExperimentConfig, opts: RunOptions) -> tuple[Batch, Any]:
    """(frame 1, the memory after frame 0), on the options' device."""
    with torch.no_grad(), autocast(opts.device, opts.amp):
        _, memory = model(frame_batch(cfg, 0).to(opts.device))
    return frame_batch(cfg, 1).to(opts.device), memory


def time_once(model: torch.nn.Module, batch: Batch, memory: Any, opts: RunOptions = RunOptions()) -> float:
    """Seconds of one forward (to a CUDA synchronize on CUDA)."""
    with torch.no_grad(), autocast(opts.device, opts.amp):
        start = time.perf_counter()
        model(batch, memory)
        if is_cuda(opts.device):
            torch.cuda.synchronize()
        return time.perf_counter() - start


def build_pair(cfg: ExperimentConfig, opts: RunOptions) -> dict[str, torch.nn.Module]:
    """{"gamead": ..., "baseline": ...} in eval mode, placed on the device (and compiled) as `opts` says."""
    cfg = cfg.replace(camera__backbone__channels_last=opts.channels_last)
    torch.manual_seed(0)
    models = {}
    for key, c in (("gamead", cfg), ("baseline", cfg.replace(modules=cfg.modules.baseline()))):
        model = place_model(build_model(c), c, opts.device).eval()
        models[key] = torch.compile(model) if opts.compile else model
    return models


def smoke_config(cfg: ExperimentConfig) -> ExperimentConfig:
    """`cfg` shrunk to seconds on a CPU (32x64 images, C = 16, few queries and layers): the dry runs' size."""
    return cfg.replace(
        camera__embed_dim=16, camera__image_height=32, camera__image_width=64, camera__backbone__depth=18,
        camera__backbone__grad_checkpoint=False, camera__decoder__num_layers=2, camera__decoder__ffn_dim=32,
        camera__decoder__num_heads=2, camera__decoder__num_groups=2, camera__detection__bank__num_queries=16,
        camera__detection__bank__num_temporal=8, camera__map__bank__num_queries=8, camera__map__bank__num_temporal=4,
        encoder__embed_dim=16, encoder__hidden_dim=16, planner__embed_dim=16, planner__num_heads=2,
        planner__ffn_dim=32, planner__num_layers=1,
    )  # fmt: skip


def compare(name: str, repeats: int, opts: RunOptions = RunOptions(), smoke: bool = False) -> dict[str, Any]:
    """Interleaved GameAD / baseline timings of one preset (`smoke`: at smoke_config's size)."""
    cfg = smoke_config(get_config(name)) if smoke else get_config(name)
    models = build_pair(cfg, opts)
    inputs = {k: prepared(m, cfg, opts) for k, m in models.items()}
    peak: dict[str, float] = {}
    for k, m in models.items():  # warm-up (and compilation)
        for _ in range(max(1, opts.warmup)):
            time_once(m, *inputs[k], opts)
    times: dict[str, list[float]] = {k: [] for k in models}
    order = list(models)
    for k in order:
        peak[k] = _peak_mib(models[k], inputs[k], opts)
    for i in range(repeats):
        for k in order if i % 2 == 0 else order[::-1]:
            times[k].append(time_once(models[k], *inputs[k], opts))
    med = {k: statistics.median(v) for k, v in times.items()}
    paired = statistics.median(a / b for a, b in zip(times["gamead"], times["baseline"], strict=True))
    params = {k: sum(p.numel() for p in m.parameters()) for k, m in models.items()}
    return {
        "preset": name + (" (smoke size)" if smoke else ""),
        "device": opts.device,
        "amp": opts.amp and is_cuda(opts.device),
        "compile": opts.compile,
        "channels_last": opts.channels_last and is_cuda(opts.device),
        "peak_mib": peak,
        "input": [cfg.camera.image_height, cfg.camera.image_width],
        "cameras": 6,
        "repeats": repeats,
        "median_s": med,
        "best_s": {k: min(v) for k, v in times.items()},
        "fps": {k: 1.0 / v for k, v in med.items()},
        "params": params,
        "ratio_of_medians": med["gamead"] / med["baseline"],
        "median_paired_ratio": paired,
    }


def _peak_mib(model: torch.nn.Module, inputs: tuple[Batch, Any], opts: RunOptions) -> float:
    """CUDA: peak allocated MiB of one forward on top of what is already allocated; CPU: NaN (not measured here)."""
    if not is_cuda(opts.device):
        return float("nan")
    torch.cuda.synchronize()
    torch.cuda.reset_peak_memory_stats()
    base = torch.cuda.memory_allocated()
    time_once(model, *inputs, opts)
    return (torch.cuda.max_memory_allocated() - base) / 2**20


def _print(result: dict[str, Any]) -> None:
    h, w = result["input"]
    how = f"{result['device']}, amp={result['amp']}, compile={result['compile']}"
    print(f"{result['preset']}: 6 cameras at {h}x{w}, batch 1, {how}, {result['repeats']} interleaved repeats")
    for k in ("gamead", "baseline"):
        print(
            f"  {k:9s} median {result['median_s'][k]:.3f} s  best {result['best_s'][k]:.3f} s  "
            f"{result['fps'][k]:.2f} FPS  ({result['params'][k] / 1e6:.1f} M parameters, "
            f"peak {result['peak_mib'][k]:.0f} MiB)"
        )
    print(f"  GameAD / baseline latency: {result['ratio_of_medians']:.3f} (medians), "
          f"{result['median_paired_ratio']:.3f} (median of paired ratios)")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--presets", nargs="+", default=["tiny-camera", "paper-camera"])
    parser.add_argument("--repeats", type=int, default=5, help="timed forwards per model")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    parser.add_argument("--json", default=None, help="also write the results here")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--no-amp", action="store_true", help="no bf16 autocast on CUDA")
    parser.add_argument("--compile", action="store_true", help="torch.compile both models (warm-up compiles)")
    parser.add_argument("--no-channels-last", action="store_true", help="plain NCHW backbone on CUDA")
    parser.add_argument("--warmup", type=int, default=1, help="untimed forwards per model (after compilation)")
    parser.add_argument("--smoke", action="store_true", help="shrink the presets to seconds on a CPU (dry runs)")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if is_cuda(args.device) and not torch.cuda.is_available():
        parser.error(f"--device {args.device}: this machine has no CUDA device")
    opts = RunOptions(args.device, not args.no_amp, args.compile, not args.no_channels_last, args.warmup)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {args.device}")
    results = []
    for name in args.presets:
        results.append(compare(name, args.repeats, opts, args.smoke))
        _print(results[-1])
    if args.json:
        write_json(results, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
