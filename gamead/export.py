"""`gamead export`: a trained model as one ONNX file that onnxruntime runs (docs/export.md).

The graph is traced from the model itself (torch.onnx's TorchScript exporter, opset 17: no custom op, since the
deformable aggregation is plain PyTorch) through a wrapper that takes flat tensors: the Batch fields the model reads
at inference (gamead.onnx_runtime.input_fields) and the previous frame's memory, and returns the whole `Outputs` and
the next `Memory` as flat tensors. Shapes are fixed: the batch size, and in object mode the padded agent and map
counts. The example the trace runs on is a real observation of the embedded world (a city episode, with the
nuScenes-rig cameras rendered at the model's image size in camera mode): the first keyframe makes the memory, the
second is traced with it. After writing, the file is run by onnxruntime over `check_frames` keyframes of that episode
with the memory carried, against the model in PyTorch, and the largest differences are returned (and refused above
`tolerance`).
"""

from __future__ import annotations

import dataclasses
import io
import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from gamead import __version__
from gamead.config import ExperimentConfig
from gamead.io import atomic_open, file_sha256
from gamead.model import GameAD
from gamead.onnx_runtime import (
    METADATA_KEY,
    OnnxModel,
    TensorSpec,
    flatten,
    input_fields,
    pad_batch,
    set_postprocessing,
    unflatten,
)
from gamead.outputs import Memory, Outputs
from gamead.types import Batch, Frame, collate

OPSET = 17
"""The ONNX opset of exported files (GridSample needs 16)."""
MAX_AGENTS = 512
"""The most agents an object-mode graph takes (below MRSA's gathered form at 18 plan modes x 32 kept agents)."""


@dataclasses.dataclass(frozen=True)
class ExportConfig:
    """How a model is exported.

    Attributes:
        batch_size: the graph's batch size (closed loop and the agent drive one episode: 1).
        max_agents, max_map: object mode: the most agents and map elements per frame the graph takes (its axes
            take any count up to these; the check runs frames padded to them too). The world's crowded city has up to
            149 agents and 29 map elements in a frame. At most MAX_AGENTS: MRSA's gathered form (more agents than
            modes x top_m) is not in the graph.
        rescore: the planner's collision-aware rescoring in the graph (PlannerConfig.rescore).
        risk_select: the risk-aware mode choice's weight in the graph (None: the checkpoint's own).
        family, seed: the world episode the trace and the check run on.
        check_frames: keyframes of that episode the check runs with the memory carried.
        tolerance: the largest absolute difference of plans and scores the check accepts.
        image_size: camera mode: (width, height) the graph takes, replacing the config's (None: the config's; a
            checkpoint trained before its config recorded the store's image size says another size than it read).
    """

    batch_size: int = 1
    max_agents: int = 160
    max_map: int = 48
    rescore: bool = True
    risk_select: float | None = None
    family: str = "city"
    seed: int = 0
    check_frames: int = 6
    tolerance: float = 1e-4
    image_size: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        for name in ("batch_size", "max_agents", "max_map", "check_frames"):
            if getattr(self, name) < 1:
                raise ValueError(f"export {name}: expected >= 1, got {getattr(self, name)}")
        if self.max_agents > MAX_AGENTS:
            raise ValueError(f"export max_agents: expected at most {MAX_AGENTS}, got {self.max_agents}")


def example_frames(cfg: ExperimentConfig, export: ExportConfig, count: int) -> list[Frame]:
    """`count` consecutive observations of a world episode (export.family, export.seed), driven by the expert, with
    cameras at the model's image size when the model reads them."""
    from gamead.world.cameras import nuscenes_rig
    from gamead.world.expert import Expert
    from gamead.world.families import family_config
    from gamead.world.scene import render_cameras
    from gamead.world.world import World

    world = World(family_config(export.family))
    expert = Expert()
    frame = world.reset(export.seed)
    expert.reset(world)
    rig = nuscenes_rig(cfg.camera.image_width, cfg.camera.image_height) if cfg.mode == "camera" else None
    frames = []
    for _ in range(count):
        if rig is not None:
            frame = dataclasses.replace(frame, cameras=render_cameras(frame, world.geometry, world.config, rig))
        frames.append(frame)
        frame = world.step(np.asarray(expert.plan(world), dtype=np.float64))
    return frames


def example_batches(frames: Sequence[Frame], batch_size: int) -> list[Batch]:
    """One batch per frame, each slot holding the same frame (is_first only at the first)."""
    return [collate([f] * batch_size, is_first=[i == 0] * batch_size) for i, f in enumerate(frames)]


class _FlatModel(nn.Module):
    """The model over flat tensors: (Batch fields..., memory tensors...) -> (outputs and next memory tensors...)."""

    def __init__(self, model: GameAD, fields: Sequence[str], batch: Batch, memory_schema: Any) -> None:
        super().__init__()
        self.model = model
        self.fields = tuple(fields)
        self.template = batch
        self.memory_schema = memory_schema

    def forward(self, *tensors: torch.Tensor) -> tuple[torch.Tensor, ...]:
        n = len(self.fields)
        fields: dict[str, Any] = dict(zip(self.fields, tensors[:n], strict=True))
        batch = dataclasses.replace(self.template, **fields)
        outputs, memory = self.model(batch, unflatten(self.memory_schema, tensors[n:]))
        return tuple(tensor for _, tensor in flat_results(outputs, memory)[1])


def flat_results(outputs: Outputs, memory: Memory) -> tuple[Any, list[tuple[str, torch.Tensor]]]:
    """flatten((outputs, memory)) with the names "outputs...." and "next_memory....": one list, tensors shared once."""
    schema, named = flatten((outputs, memory))
    rename = {"0": "outputs", "1": "next_memory"}
    return schema, [(rename[name.split(".", 1)[0]] + name[1:], tensor) for name, tensor in named]


def export_model(
    model: GameAD,
    cfg: ExperimentConfig,
    out: str | os.PathLike,
    export: ExportConfig = ExportConfig(),
    extra: dict[str, Any] | None = None,
) -> dict[str, float]:
    """Write `model` (trained with `cfg`) to `out` as one ONNX file (module docstring); returns the check's largest
    differences {"plan": ..., "scores": ..., "frames": n}. `extra`: more metadata (the checkpoint's hash, step)."""
    model = model.eval()
    set_postprocessing(model, export.rescore, export.risk_select, "export")
    fields = input_fields(cfg.mode)
    frames = example_frames(cfg, export, max(2, export.check_frames))
    batches = example_batches(frames, export.batch_size)
    first, second = (pad_batch(b, 1, 1) for b in batches[:2])
    with torch.no_grad():
        _, memory = model(first, None)
        outputs, next_memory = model(second, memory)
    axes = _dynamic_axes(model, cfg, first, second) if cfg.mode == "object" else {}
    memory_schema, memory_named = flatten(memory, "memory", dedupe=False)
    schema, out_named = flat_results(outputs, next_memory)
    inputs = [(name, getattr(second, name)) for name in fields] + memory_named
    wrapper = _FlatModel(model, fields, second, memory_schema).eval()  # export restores the wrapper's mode after
    buffer = io.BytesIO()
    fastpath = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)  # nn.MultiheadAttention's fused eval kernel has no ONNX form
    try:
        _trace(wrapper, inputs, [n for n, _ in out_named], buffer, axes)
    finally:
        torch.backends.mha.set_fastpath_enabled(fastpath)
    meta = {
        "version": __version__,
        "preset": cfg.name,
        "config": cfg.to_dict(),
        "mode": cfg.mode,
        "planner": model.planner is not None,
        "batch_size": export.batch_size,
        "max_agents": export.max_agents if cfg.mode == "object" else None,
        "max_map": export.max_map if cfg.mode == "object" else None,
        "rescore": export.rescore,
        "risk_select": None if model.planner is None else model.planner.cfg.risk_select,
        "fields": list(fields),
        "inputs": [TensorSpec.of(name, t, list(axes.get(name, {}))).to_json() for name, t in inputs],
        "outputs": schema["tuple"][0],
        "memory": schema["tuple"][1],
        "output_names": [n for n, _ in out_named],
        "checkpoint_sha256": None,
        "step": None,
        **(extra or {}),
    }
    _write_with_metadata(buffer.getvalue(), meta, Path(out))
    runtime = OnnxModel(out)
    result = check_parity(model, runtime, batches[: export.check_frames], export.tolerance)
    if cfg.mode == "object":  # the largest frames the file takes: the same episode's first keyframes, padded
        full = [pad_batch(b, export.max_agents, export.max_map) for b in batches[:2]]
        padded = check_parity(model, runtime, full, export.tolerance)
        result = {k: max(v, padded.get(k, 0.0)) if k != "frames" else v + padded[k] for k, v in result.items()}
    return result


def _atan2(g: Any, y: Any, x: Any) -> Any:
    """aten::atan2 in ONNX (which has no atan2) with torch's values at zeros: atan(y / x) moved by +-pi where x is
    negative or -0 (the sign of a zero read from 1 / zero), and 0 where both are zeros. torch.onnx's own form gives
    NaN at (0, 0), which a standing agent's heading meets."""

    def const(value: float) -> Any:
        return g.op("CastLike", g.op("Constant", value_t=torch.tensor(value)), x)

    zero, one, pi = const(0.0), const(1.0), const(float(np.pi))

    def negative(v: Any) -> Any:  # v < 0, or v is -0
        return g.op("Or", g.op("Less", v, zero), g.op("Less", g.op("Div", one, v), zero))

    both_zero = g.op("And", g.op("Equal", x, zero), g.op("Equal", y, zero))
    safe_x = g.op("Where", both_zero, one, x)
    base = g.op("Where", both_zero, zero, g.op("Atan", g.op("Div", y, safe_x)))
    turned = g.op("Where", negative(y), g.op("Sub", base, pi), g.op("Add", base, pi))
    return g.op("Where", negative(x), turned, base)


Axes = dict[str, dict[int, str]]
"""torch.onnx's dynamic_axes: per input or output name, its axes of any size and their names."""


def _dynamic_axes(model: GameAD, cfg: ExperimentConfig, first: Batch, second: Batch) -> Axes:
    """The axes of every input, memory tensor and output that follow the agent and map counts (object mode): those
    whose sizes change when both frames get 3 more masked agents and map elements."""
    grown = [pad_batch(b, b.agent_boxes.shape[1] + 3, b.map_polylines.shape[1] + 3) for b in (first, second)]
    named = []
    for a, b in ((first, second), grown):
        with torch.no_grad():
            _, memory = model(a, None)
            outputs, next_memory = model(b, memory)
        inputs = [(name, getattr(b, name)) for name in input_fields(cfg.mode)] + flatten(memory, "memory", False)[1]
        named.append(inputs + flat_results(outputs, next_memory)[1])
    axes: Axes = {}
    for (name, x), (_, y) in zip(*named, strict=True):
        changed = {d: f"{name}.{d}" for d in range(x.dim()) if x.shape[d] != y.shape[d]}
        if changed:
            axes[name] = changed
    return axes


def _trace(wrapper: nn.Module, inputs: list[tuple[str, torch.Tensor]], output_names: list[str], buffer: io.BytesIO,
           axes: Axes) -> None:  # fmt: skip
    """torch.onnx.export of the flat wrapper (TorchScript tracer) into `buffer`, with `_atan2` and the dynamic
    `axes`."""
    torch.onnx.register_custom_op_symbolic("aten::atan2", _atan2, OPSET)
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation and tracer notes
            torch.onnx.export(
                wrapper, tuple(t for _, t in inputs), buffer,  # type: ignore[arg-type]  # file objects work too
                input_names=[n for n, _ in inputs],
                output_names=output_names, opset_version=OPSET, dynamo=False, do_constant_folding=True,
                dynamic_axes=axes,
            )  # fmt: skip
    except Exception as err:  # torch.onnx raises its own kinds (unsupported operator, tracer errors)
        where = _failing_part(err, wrapper, inputs)
        raise ValueError(f"export: the model cannot be exported: {_first_line(err)}{where}") from err
    finally:
        torch.onnx.unregister_custom_op_symbolic("aten::atan2", OPSET)


def _first_line(err: BaseException) -> str:
    return str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__


def _failing_part(err: BaseException, wrapper: nn.Module, inputs: list[tuple[str, torch.Tensor]]) -> str:
    """Where in gamead the failure is: the deepest gamead line of the traceback (a tracer error), or, for an operator
    ONNX lacks, the first line of the traced graph that calls it; "" when neither is found."""
    import re
    import traceback

    frames = [f for f in traceback.extract_tb(err.__traceback__) if f"{os.sep}gamead{os.sep}" in f.filename]
    inside = [f for f in frames if not f.filename.endswith(f"{os.sep}export.py")]
    if inside:
        return f" (in {Path(inside[-1].filename).name}:{inside[-1].lineno}, {inside[-1].name})"
    operator = re.search(r"operator '([\w:.]+)'", str(err))
    if operator is None:
        return ""
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        traced = torch.jit.trace(wrapper, tuple(t for _, t in inputs), check_trace=False)
    for node in traced.inlined_graph.nodes():
        if node.kind() == operator.group(1):
            source = re.search(r"([\w/.-]+\.py)\((\d+)\): (\w+)", node.sourceRange())
            if source:
                return f" (in {Path(source.group(1)).name}:{source.group(2)}, {source.group(3)})"
    return ""


def _write_with_metadata(model_bytes: bytes, meta: dict[str, Any], out: Path) -> None:
    """The exported bytes with the gamead record in metadata_props, written atomically."""
    import json

    import onnx

    proto = onnx.load_from_string(model_bytes)
    entry = proto.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, json.dumps(meta, sort_keys=True)
    proto.producer_name, proto.producer_version = "gamead", __version__
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(out, "wb") as handle:
        handle.write(proto.SerializeToString())


def check_parity(model: GameAD, onnx_model: OnnxModel, batches: Sequence[Batch], tolerance: float) -> dict[str, float]:
    """Run both over `batches` in order with each one's own memory carried; the largest absolute differences of the
    chosen plan and the command's rescored scores (and in camera mode of the detection scores, sorted: `_compared`).
    Raises ValueError above `tolerance`."""
    torch_memory: Memory | None = None
    onnx_memory: Memory | None = None
    worst: dict[str, float] = {}
    for batch in batches:
        with torch.no_grad():
            expected, torch_memory = model(batch, torch_memory)
        got, onnx_memory = onnx_model(batch, onnx_memory)
        for name, (a, b) in _compared(expected, got).items():
            worst[name] = max(worst.get(name, 0.0), largest_difference(a, b))
    worst["frames"] = len(batches)
    bad = {k: v for k, v in worst.items() if k != "frames" and not v <= tolerance}
    if bad:
        raise ValueError(f"export: onnxruntime differs from PyTorch by {bad} (tolerance {tolerance})")
    return worst


def largest_difference(a: torch.Tensor, b: torch.Tensor) -> float:
    """max |a - b| (0 for empty tensors), inf where exactly one of them is NaN or they differ in shape."""
    if a.shape != b.shape:
        return float("inf")
    if not a.numel():
        return 0.0
    a, b = a.double(), b.double()
    differ = torch.where(torch.isnan(a) & torch.isnan(b), torch.zeros_like(a), (a - b).abs())
    return float(torch.nan_to_num(differ, nan=float("inf")).max())


def _compared(expected: Outputs, got: Outputs) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    pairs = {}
    if (expected.planner is None) != (got.planner is None) or (expected.perception is None) != (got.perception is None):
        raise ValueError("export check: the exported graph does not return the parts PyTorch's model returns")
    if expected.planner is not None and got.planner is not None:
        pairs["plan"] = (expected.planner.plan, got.planner.plan)
        pairs["scores"] = (expected.planner.command_scores, got.planner.command_scores)
    if expected.perception is not None and got.perception is not None:
        # sorted: the decoder orders its queries by confidence after the first layer, so queries whose confidences
        # are within float rounding may trade places (the same detections, permuted)
        sort = lambda x: x.sort(-1, descending=True).values  # noqa: E731
        pairs["detection_confidence"] = (
            sort(expected.perception.detection.confidence),
            sort(got.perception.detection.confidence),
        )
    return pairs


def export_checkpoint(ckpt: str | os.PathLike, out: str | os.PathLike, export: ExportConfig = ExportConfig()) -> dict:
    """`gamead export`: load a checkpoint, export it to `out`; returns the check's differences and the file's size."""
    from gamead.checkpoint import model_from_checkpoint

    model, cfg, state = model_from_checkpoint(ckpt)
    if export.image_size is not None and cfg.mode == "camera":
        cfg = cfg.replace(camera__image_width=export.image_size[0], camera__image_height=export.image_size[1])
    digest = file_sha256(ckpt)
    result = export_model(model, cfg, out, export, {"checkpoint_sha256": digest, "step": int(state["step"])})
    return {**result, "bytes": Path(out).stat().st_size}
