"""Device choices shared by training, evaluation and the benchmarks: autocast, channels_last, torch.compile.

Each decision is a small function of the device string and a config switch, so that the CUDA-only branches are chosen
(and tested) on a machine without a GPU:

- `autocast(device, enabled)`: bf16 autocast on CUDA, a disabled context on CPU, for training (`train.amp`) and
  inference (evaluate, bench/model_latency.py).
- `wants_channels_last(device, enabled)` / `apply_channels_last(module, device, enabled)`: the camera backbone's conv
  weights in channels_last (NHWC) on CUDA, where cuDNN's tensor-core kernels want it; a no-op on CPU
  (`camera.backbone.channels_last`). `ImageEncoder.forward` follows the layout of its first conv weight, so the
  images are converted only where the weights were.
- `compile_model(module, device, enabled)`: torch.compile where `train.compile` asks for it, or a clear error when
  this torch build cannot compile.
"""

from __future__ import annotations

import contextlib
from typing import Any, cast

import torch
from torch import nn


def is_cuda(device: str | torch.device) -> bool:
    """Whether `device` ("cpu", "cuda", "cuda:1", torch.device(...)) names a CUDA device."""
    return torch.device(device).type == "cuda"


def autocast_settings(device: str | torch.device, enabled: bool = True) -> tuple[str, bool]:
    """(device type, on) of `autocast`: ("cuda", enabled) on CUDA, ("cpu", False) on CPU."""
    cuda = is_cuda(device)
    return ("cuda" if cuda else "cpu"), enabled and cuda


def autocast(device: str | torch.device, enabled: bool = True) -> contextlib.AbstractContextManager[Any]:
    """bf16 autocast on CUDA when `enabled`; on CPU (or disabled) a context that changes nothing."""
    kind, on = autocast_settings(device, enabled)
    return torch.autocast(kind, dtype=torch.bfloat16, enabled=on)


def wants_channels_last(device: str | torch.device, enabled: bool = True) -> bool:
    """Whether the camera backbone runs channels_last: on CUDA when `enabled`, never on CPU (where the oneDNN
    convolutions gain nothing from it for these sizes and every other op would see strided tensors)."""
    return enabled and is_cuda(device)


def apply_channels_last(module: nn.Module, device: str | torch.device, enabled: bool = True) -> bool:
    """Convert the 4-d parameters and buffers of `module` (an ImageEncoder) to channels_last when
    `wants_channels_last(device, enabled)`; returns whether it did. Values are unchanged, only their strides."""
    if not wants_channels_last(device, enabled):
        return False
    # nn.Module.to parses memory_format at runtime (torch._C._nn._parse_to); torch's overloads for it omit it
    module.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    return True


def memory_format_of(weight: torch.Tensor) -> torch.memory_format:
    """torch.channels_last for a 4-d weight stored NHWC (and not also plain contiguous), else contiguous_format."""
    nhwc = weight.ndim == 4 and weight.is_contiguous(memory_format=torch.channels_last)
    return torch.channels_last if nhwc and not weight.is_contiguous() else torch.contiguous_format


def compile_model(module: nn.Module, device: str | torch.device, enabled: bool) -> nn.Module:
    """torch.compile(module) when `enabled` (train.compile), else `module` itself.

    Raises RuntimeError naming `train.compile` when this torch build has no torch.compile or its default backend
    cannot run on `device` (dynamo unsupported on this Python, say); the compiled module shares its parameters with
    `module`, so checkpoints keep the plain names.
    """
    if not enabled:
        return module
    if not hasattr(torch, "compile"):
        raise RuntimeError(f"train.compile: torch {torch.__version__} has no torch.compile; set train.compile false")
    try:
        # torch.compile of an nn.Module returns a torch._dynamo OptimizedModule (an nn.Module wrapping it); the
        # stub types the result as a plain callable of the same signature
        return cast(nn.Module, torch.compile(module))
    except RuntimeError as err:  # e.g. "Dynamo is not supported on Python 3.x"
        raise RuntimeError(
            f"train.compile: torch.compile is not available on {torch.device(device).type} with torch "
            f"{torch.__version__} ({err}); set train.compile false"
        ) from err
