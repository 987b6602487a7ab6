"""An exported model file (`gamead export`) run by onnxruntime, called like the model it came from.

`OnnxModel(path)(batch, memory) -> (Outputs, Memory)` is GameAD's own contract (docs/architecture.md), so the
closed loop, `gamead eval` and the Bench2Drive agent drive a .onnx file where they would drive a checkpoint
(`load_model`). The file holds one graph of fixed shapes (ONNX Runtime needs no Python control flow) and, in its
metadata under `gamead`, a JSON record (docs/export.md):

- `config` (ExperimentConfig.to_dict), `preset`, `version` (gamead's), `checkpoint_sha256`, `step`;
- `batch_size` (fixed), and in object mode `max_agents` / `max_map`: the most agents and map elements the graph
  was checked for (their axes take any size up to these; a frame with more is refused, naming the field);
- `rescore` and `risk_select`: the planner's post-processing baked into the graph;
- `inputs`: the Batch fields the graph reads, then the memory tensors (name, shape, dtype), in the graph's order;
- `outputs` and `memory`: the trees (`flatten`'s schema) that turn the output tensors back into `Outputs` and the
  next `Memory`.

Memory is explicit: the graph takes the previous frame's memory tensors and returns the next ones. Before a
sequence's first frame there is no memory; this module then feeds zeros and sets `is_first`, which resets every part
of the memory inside the graph, exactly as GameAD does with `memory=None`.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from gamead import outputs as outputs_lib
from gamead import types as types_lib
from gamead.config import ExperimentConfig, PlannerConfig, migrate_config
from gamead.outputs import Memory, Outputs
from gamead.types import Batch

METADATA_KEY = "gamead"
"""The ONNX metadata_props key of the JSON record (module docstring)."""

OBJECT_FIELDS: tuple[str, ...] = (
    "timestamp", "is_first", "ego_pose", "ego_status", "ego_history", "ego_history_mask", "command",
    "agent_boxes", "agent_velocity", "agent_class", "agent_track_id", "agent_mask",
    "map_polylines", "map_class", "map_mask",
)  # fmt: skip
"""The Batch fields an object-mode model reads at inference (the ObjectEncoder's and the planner's)."""
CAMERA_FIELDS: tuple[str, ...] = (
    "timestamp", "is_first", "ego_pose", "ego_status", "ego_history", "ego_history_mask", "command",
    "images", "intrinsics", "lidar2img",
)  # fmt: skip
"""The Batch fields a camera-mode model reads at inference (perception's and the planner's)."""
AGENT_FIELDS: tuple[str, ...] = ("agent_boxes", "agent_velocity", "agent_class", "agent_track_id", "agent_mask")
MAP_FIELDS: tuple[str, ...] = ("map_polylines", "map_class", "map_mask")
_PAD_VALUE = {"agent_track_id": -1}
"""Padding of the per-agent fields besides 0 / False (a padded agent has no track)."""


def input_fields(mode: str) -> tuple[str, ...]:
    """The Batch fields a model of `mode` ("object" / "camera") reads at inference."""
    if mode not in ("object", "camera"):
        raise ValueError(f"config.mode: expected 'object' or 'camera', got {mode!r}")
    return OBJECT_FIELDS if mode == "object" else CAMERA_FIELDS


# --- trees of dataclasses <-> flat tensor lists -------------------------------------------------------------------

_CLASSES: dict[str, type] = {
    name: cls
    for module in (outputs_lib, types_lib)
    for name, cls in vars(module).items()
    if isinstance(cls, type) and dataclasses.is_dataclass(cls) and cls.__module__ == module.__name__
}
"""The dataclasses a tree may hold, by name (gamead.outputs' and gamead.types')."""


def flatten(tree: Any, prefix: str = "", dedupe: bool = True) -> tuple[Any, list[tuple[str, torch.Tensor]]]:
    """(schema, [(name, tensor)]) of a tree of dataclasses, lists, tuples, tensors, None and plain values.

    The schema is JSON: a tensor is {"tensor": i} (its index in the list), a dataclass {"class": name, "fields":
    {...}}, a list {"list": [...]}, a tuple {"tuple": [...]}, a plain value {"value": v}, None null. With `dedupe` a
    tensor met twice (the same object) is listed once, so that a graph output is never duplicated; without, every
    leaf has its own entry, so that the count depends only on the tree's shape (graph inputs). Names are dotted paths
    ("planner.plan", "perception.detection.layers.0.anchor").
    """
    tensors: list[tuple[str, torch.Tensor]] = []
    seen: dict[int, int] = {}

    def walk(node: Any, name: str) -> Any:
        if node is None:
            return None
        if isinstance(node, torch.Tensor):
            if not dedupe or id(node) not in seen:
                seen[id(node)] = len(tensors)
                tensors.append((name, node))
            return {"tensor": seen[id(node)] if dedupe else len(tensors) - 1}
        if dataclasses.is_dataclass(node) and not isinstance(node, type):
            cls = type(node).__name__
            if _CLASSES.get(cls) is not type(node):
                raise TypeError(f"flatten: {name or 'tree'} is a {cls}, not a gamead.outputs / gamead.types class")
            fields = {f.name: walk(getattr(node, f.name), _join(name, f.name)) for f in dataclasses.fields(node)}
            return {"class": cls, "fields": fields}
        if isinstance(node, list | tuple):
            kind = "list" if isinstance(node, list) else "tuple"
            return {kind: [walk(item, _join(name, str(i))) for i, item in enumerate(node)]}
        if isinstance(node, bool | int | float | str):
            return {"value": node}
        raise TypeError(f"flatten: {name or 'tree'} holds a {type(node).__name__}")

    return walk(tree, prefix), tensors


def unflatten(schema: Any, tensors: Sequence[torch.Tensor]) -> Any:
    """The tree `flatten` described with `schema`, holding `tensors` (in flatten's order)."""
    if schema is None:
        return None
    if "tensor" in schema:
        return tensors[schema["tensor"]]
    if "class" in schema:
        if schema["class"] not in _CLASSES:
            raise ValueError(f"unflatten: unknown class {schema['class']!r}")
        fields = {name: unflatten(value, tensors) for name, value in schema["fields"].items()}
        return _CLASSES[schema["class"]](**fields)
    if "list" in schema:
        return [unflatten(item, tensors) for item in schema["list"]]
    if "tuple" in schema:
        return tuple(unflatten(item, tensors) for item in schema["tuple"])
    return schema["value"]


def _join(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


# --- the file's inputs ------------------------------------------------------------------------------------------


def pad_batch(batch: Batch, agents: int, map_elements: int) -> Batch:
    """`batch` with its agent axis padded to at least `agents` and its map axis to at least `map_elements` (masked
    entries, track id -1). The model's outputs do not change (tests/test_export.py checks it)."""
    n, k = batch.agent_boxes.shape[1], batch.map_polylines.shape[1]
    changes: dict[str, Any] = {name: _pad_axis1(getattr(batch, name), max(n, agents), _PAD_VALUE.get(name, 0))
                               for name in AGENT_FIELDS}  # fmt: skip
    changes.update({name: _pad_axis1(getattr(batch, name), max(k, map_elements), 0) for name in MAP_FIELDS})
    return dataclasses.replace(batch, **changes)


def check_counts(batch: Batch, max_agents: int, max_map: int, where: str = "model") -> None:
    """A ValueError naming the field when a frame holds more agents or map elements than an exported graph was
    checked for (`gamead export --max-agents / --max-map`)."""
    n, k = batch.agent_boxes.shape[1], batch.map_polylines.shape[1]
    if n > max_agents:
        raise ValueError(f"{where}: the frame has {n} agents (agent_boxes), the file takes at most {max_agents} "
                         f"(export again with a larger --max-agents)")  # fmt: skip
    if k > max_map:
        raise ValueError(f"{where}: the frame has {k} map elements (map_polylines), the file takes at most {max_map} "
                         f"(export again with a larger --max-map)")  # fmt: skip


def _pad_axis1(x: torch.Tensor, size: int, value: float) -> torch.Tensor:
    """x (B, n, ...) padded with `value` to (B, size, ...)."""
    if x.shape[1] == size:
        return x
    pad = x.new_full((x.shape[0], size - x.shape[1], *x.shape[2:]), value)
    return torch.cat([x, pad], 1)


@dataclasses.dataclass(frozen=True)
class TensorSpec:
    """One graph input: its name, shape (None for an axis of any size: agents, map elements) and dtype (numpy's
    name)."""

    name: str
    shape: tuple[int | None, ...]
    dtype: str

    @staticmethod
    def of(name: str, tensor: torch.Tensor, dynamic: Sequence[int] = ()) -> TensorSpec:
        shape = tuple(None if d in dynamic else int(s) for d, s in enumerate(tensor.shape))
        return TensorSpec(name, shape, _dtype(tensor))

    def accepts(self, shape: Sequence[int]) -> bool:
        return len(shape) == len(self.shape) and all(e is None or e == s for e, s in zip(self.shape, shape))

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "shape": list(self.shape), "dtype": self.dtype}

    @staticmethod
    def from_json(data: dict[str, Any]) -> TensorSpec:
        shape = tuple(None if s is None else int(s) for s in data["shape"])
        return TensorSpec(str(data["name"]), shape, str(data["dtype"]))


def _dtype(tensor: torch.Tensor) -> str:
    return str(torch.empty(0, dtype=tensor.dtype).numpy().dtype)


# --- running the file -------------------------------------------------------------------------------------------


def _session(path: Path, providers: Sequence[str] | None, threads: int | None = None) -> Any:
    """An onnxruntime InferenceSession of `path` (CUDA first where its provider is present, then the CPU), with
    `threads` intra-op threads (None: onnxruntime's default, every core)."""
    try:
        import onnxruntime
    except ImportError as err:
        raise ValueError(f"{path}: running an ONNX file needs onnxruntime (pip install 'gamead[export]')") from err
    if providers is None:
        available = onnxruntime.get_available_providers()
        providers = [p for p in ("CUDAExecutionProvider", "CPUExecutionProvider") if p in available]
    options = onnxruntime.SessionOptions()
    options.log_severity_level = 3
    if threads is not None:
        options.intra_op_num_threads = threads
    try:
        return onnxruntime.InferenceSession(str(path), sess_options=options, providers=list(providers))
    except Exception as err:  # onnxruntime raises its own error types for unreadable / invalid files
        raise ValueError(f"{path}: not a readable ONNX file ({str(err).splitlines()[0]})") from err


def read_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """The `gamead` record of an exported file (module docstring); a ValueError naming the file otherwise."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such ONNX file")
    return _metadata_of(_session(path, ["CPUExecutionProvider"]), path)


def _metadata_of(session: Any, path: Path) -> dict[str, Any]:
    props = session.get_modelmeta().custom_metadata_map
    if METADATA_KEY not in props:
        raise ValueError(f"{path}: an ONNX file without gamead's metadata (not written by `gamead export`)")
    try:
        return json.loads(props[METADATA_KEY])
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: its gamead metadata is not valid JSON ({err})") from err


@dataclasses.dataclass
class OnnxPlanner:
    """What consumers read of a model's planner: its config (rescore and risk_select as baked into the file)."""

    cfg: PlannerConfig


class OnnxModel:
    """An exported file run by onnxruntime: `outputs, memory = model(batch, memory)` like the GameAD it came from.

    Args:
        path: the file.  providers: onnxruntime execution providers (None: CUDA where present, then the CPU).
        threads: intra-op threads (None: as many as torch uses, torch.get_num_threads(), which follows
            OMP_NUM_THREADS: onnxruntime's own default takes every core and spins, which a busy machine punishes).

    Attributes:
        path: the file.  meta: its gamead record.  config: the ExperimentConfig it was exported from.
        planner: an OnnxPlanner (the planner config with the baked post-processing) or None for a stage-1 file.
    """

    def __init__(
        self, path: str | os.PathLike, providers: Sequence[str] | None = None, threads: int | None = None
    ) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"{self.path}: no such ONNX file")
        self.session = _session(self.path, providers, torch.get_num_threads() if threads is None else threads)
        self.meta = _metadata_of(self.session, self.path)
        try:
            self.config = ExperimentConfig.from_dict(migrate_config(self.meta["config"]))
            self.inputs = [TensorSpec.from_json(spec) for spec in self.meta["inputs"]]
            self.fields = tuple(self.meta["fields"])
            self.batch_size = int(self.meta["batch_size"])
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{self.path}: its gamead metadata is incomplete ({err})") from err
        self.planner = None
        if self.meta.get("planner", False):
            planner_cfg = dataclasses.replace(
                self.config.planner, rescore=bool(self.meta["rescore"]), risk_select=float(self.meta["risk_select"])
            )
            self.planner = OnnxPlanner(planner_cfg)
        self._output_names = [o.name for o in self.session.get_outputs()]
        self._graph_inputs = {i.name for i in self.session.get_inputs()}  # the exporter drops inputs never read
        if not self._graph_inputs <= {spec.name for spec in self.inputs}:
            raise ValueError(f"{self.path}: its graph inputs do not match its gamead metadata")

    @property
    def needs_images(self) -> bool:
        return self.config.mode == "camera"

    def eval(self) -> OnnxModel:
        """Inference only (GameAD's nn.Module API, for the consumers)."""
        return self

    def to(self, device: torch.device | str) -> OnnxModel:
        """The session picked its execution provider when it opened; outputs come back as CPU tensors."""
        return self

    def __call__(self, batch: Batch, memory: Memory | None = None) -> tuple[Outputs, Memory]:
        if batch.batch_size != self.batch_size:
            raise ValueError(f"{self.path}: exported for batch size {self.batch_size}, got a batch of "
                             f"{batch.batch_size} (export again with --batch-size {batch.batch_size})")  # fmt: skip
        if self.config.mode == "object":  # at least one (masked) agent and map element: the graph's own minimum
            check_counts(batch, int(self.meta["max_agents"]), int(self.meta["max_map"]), str(self.path))
            batch = pad_batch(batch, 1, 1)
        feeds = {name: getattr(batch, name) for name in self.fields}
        if memory is None:  # no memory yet: empty tensors, reset inside the graph by is_first (module docstring)
            feeds["is_first"] = torch.ones_like(batch.is_first)
            memory_tensors = [_empty(spec) for spec in self._memory_specs]
        else:
            _, named = flatten(memory, "memory", dedupe=False)
            memory_tensors = [tensor for _, tensor in named]
        values = [feeds[name] for name in self.fields] + list(memory_tensors)
        arrays = self._check_inputs(values)
        results = self.session.run(self._output_names, arrays)
        tensors = [torch.from_numpy(np.ascontiguousarray(r)) for r in results]
        return unflatten(self.meta["outputs"], tensors), unflatten(self.meta["memory"], tensors)

    @property
    def _memory_specs(self) -> list[TensorSpec]:
        return self.inputs[len(self.fields) :]

    def _check_inputs(self, values: Sequence[torch.Tensor]) -> dict[str, np.ndarray]:
        if len(values) != len(self.inputs):
            raise ValueError(f"{self.path}: expected {len(self.inputs)} input tensors, got {len(values)} (a memory "
                             f"from another model?)")  # fmt: skip
        arrays = {}
        for spec, value in zip(self.inputs, values, strict=True):
            if spec.name not in self._graph_inputs:
                continue
            array = value.detach().cpu().numpy()
            if not spec.accepts(array.shape):
                raise ValueError(f"{self.path}: input {spec.name}: expected shape {spec.shape}, got "
                                 f"{tuple(array.shape)}")  # fmt: skip
            arrays[spec.name] = array.astype(spec.dtype, copy=False)
        return arrays


def _empty(spec: TensorSpec) -> torch.Tensor:
    """A memory tensor before the first frame: -1 for integers (track ids, commands: "none"), else 0 / False."""
    dtype = _torch_dtype(spec.dtype)
    fill = -1 if not dtype.is_floating_point and dtype != torch.bool else 0
    return torch.full(tuple(1 if s is None else s for s in spec.shape), fill, dtype=dtype)


def _torch_dtype(name: str) -> torch.dtype:
    return torch.from_numpy(np.zeros(0, dtype=name)).dtype


# --- the one loader of either kind of model file ----------------------------------------------------------------


def is_onnx(path: str | os.PathLike) -> bool:
    """Whether a model path names an exported file (by its .onnx suffix)."""
    return Path(path).suffix.lower() == ".onnx"


def load_model(path: str | os.PathLike) -> tuple[Any, ExperimentConfig, dict[str, Any]]:
    """(model, config, state) of a checkpoint (GameAD, its config, the checkpoint dict) or of an exported .onnx
    file (OnnxModel, the config it was exported from, its gamead metadata)."""
    if is_onnx(path):
        model = OnnxModel(path)
        return model, model.config, model.meta
    from gamead.checkpoint import model_from_checkpoint

    return model_from_checkpoint(path)


def set_postprocessing(model: Any, rescore: bool, risk_select: float | None, where: str,
                       rescore_confidence: float | None = None) -> None:  # fmt: skip
    """Set a loaded model's collision-aware rescoring, (None: keep its own) risk-aware choice weight and (None: keep
    its own) rescoring confidence threshold. A GameAD takes any; an exported file has them in its graph and refuses
    others, naming the export flags."""
    if model.planner is None:
        return
    if isinstance(model, OnnxModel):
        cfg = model.planner.cfg
        if rescore != cfg.rescore:
            flag = "without --no-rescore" if rescore else "with --no-rescore"
            raise ValueError(f"{where}: the file was exported with rescoring {'on' if cfg.rescore else 'off'}; "
                             f"export it again {flag}")  # fmt: skip
        if risk_select is not None and float(risk_select) != cfg.risk_select:
            raise ValueError(f"{where}: the file was exported with risk_select {cfg.risk_select}; export it again "
                             f"with --risk-select {risk_select}")  # fmt: skip
        if rescore_confidence is not None and float(rescore_confidence) != cfg.rescore_confidence:
            raise ValueError(f"{where}: the file was exported with rescore_confidence {cfg.rescore_confidence}; "
                             f"drive the checkpoint to rescore at {rescore_confidence}")  # fmt: skip
        return
    model.planner.cfg = dataclasses.replace(model.planner.cfg, rescore=rescore)
    if risk_select is not None:
        model.planner.cfg = dataclasses.replace(model.planner.cfg, risk_select=risk_select)
    if rescore_confidence is not None:
        model.planner.cfg = dataclasses.replace(model.planner.cfg, rescore_confidence=float(rescore_confidence))
