"""Open-loop evaluation of a checkpoint: run the model over a store in sequence order, write the planning .npz
(gamead.metrics.planning's results format) and the metric JSON.

Each batch slot walks whole scenes in time order (the store's SequenceSampler without shuffling), carrying the
planner memory as in training, so RCES and the temporal attention see the same history they would online. Every
frame is recorded once (the sampler's end-of-epoch padding repeats are dropped). The GT command is used at test time
(as the peers do).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from gamead.device import autocast
from gamead.model import GameAD, place_model
from gamead.outputs import Outputs
from gamead.types import Batch

if TYPE_CHECKING:
    from gamead.metrics.planning import Convention

RESULTS_NPZ = "planning.npz"
METRICS_JSON = "metrics.json"


def _pad_axis(arrays: list[np.ndarray], axis: int) -> np.ndarray:
    """Concatenate per-batch arrays (S_i, T, F_i, ...) along samples, padding axis `axis` to the largest F."""
    size = max(a.shape[axis] for a in arrays)
    out = []
    for a in arrays:
        pad = [(0, 0)] * a.ndim
        pad[axis] = (0, size - a.shape[axis])
        out.append(np.pad(a, pad))
    return np.concatenate(out, 0)


def result_rows(batch: Batch, plan: torch.Tensor, keep: list[int]) -> dict[str, np.ndarray]:
    """Planning-results rows (gamead.metrics.planning format, plus frame_index) of the kept batch slots.

    `plan` (B, T, 2) is any planner's plan for the batch; the GT, boxes and poses come from the batch.
    """
    k = torch.as_tensor(keep, dtype=torch.long)
    return {
        "pred": plan.detach().float().cpu()[k].numpy().astype(np.float64),
        "gt": batch.ego_future[k].numpy().astype(np.float64),
        "gt_mask": batch.ego_future_mask[k].numpy(),
        "boxes": batch.future_boxes[k].numpy().astype(np.float64),
        "box_mask": batch.future_box_mask[k].numpy(),
        "box_vel": batch.future_box_velocity[k].numpy().astype(np.float64),
        "scene": np.asarray([batch.scene_id[i] for i in keep]),
        "timestamp": batch.timestamp[k].numpy(),
        "ego_pose": batch.ego_pose[k].numpy().astype(np.float64),
        "frame_index": batch.frame_index[k].numpy(),
    }


@torch.no_grad()
def run_model(
    model: GameAD, data: str | os.PathLike, scenes: Sequence[str] | None = None, batch_size: int = 8,
    device: str = "cpu", progress: bool = True, on_batch: Callable[[Batch, Outputs, list[int]], None] | None = None,
    amp: bool = False,
) -> dict[str, np.ndarray]:  # fmt: skip
    """Planning results (metrics format, plus frame_index) of `model` over the store's scenes, in dataset order; {}
    for a model without a planner (stage 1).

    The store is loaded with its images when the model reads them. `on_batch(batch, out, keep)` sees every batch's
    output and the slots recorded from it (perception samples are collected this way, `CameraSamples.add`). `amp`:
    bf16 autocast on CUDA (gamead.device.autocast; nothing on CPU); the recorded arrays are float64 either way.
    """
    from tqdm import tqdm

    from gamead.data.loader import FrameDataset, SequenceSampler, collate_indexed

    dataset = FrameDataset(data, scenes=scenes, cameras=model.needs_images)
    sampler = SequenceSampler(dataset, min(batch_size, len(dataset.scenes)), shuffle=False)
    model = model.to(device).eval()
    memory, seen, parts, order = None, set(), [], []
    for items in tqdm(sampler, desc="eval", unit="batch", disable=not progress):
        batch = collate_indexed([(dataset[i], first) for i, first in items])
        with autocast(device, amp):
            out, memory = model(batch.to(device), memory)
        keep = []
        for slot, (i, _) in enumerate(items):
            if i not in seen:  # two slots may repeat a frame within one batch (end-of-epoch padding)
                seen.add(i)
                keep.append(slot)
        if keep and on_batch is not None:
            on_batch(batch, out, keep)
        if keep and out.planner is not None:
            parts.append(result_rows(batch, out.plan, keep))
            order += [items[slot][0] for slot in keep]
    if not parts:  # a perception-only (stage-1) model: on_batch saw everything there is
        return {}
    rank = np.argsort(np.asarray(order), kind="stable")
    merged = {}
    for key in parts[0]:
        values = [p[key] for p in parts]
        merged[key] = (_pad_axis(values, 2) if key in ("boxes", "box_mask", "box_vel") else np.concatenate(values))[
            rank
        ]
    return merged


@torch.no_grad()
def heldout_loss(
    model: GameAD, cfg: Any, data: str | os.PathLike, scenes: Sequence[str], batch_size: int = 8
) -> dict[str, float]:
    """Every loss term of `model` (training config `cfg`) on held-out `scenes`, in eval mode, frame-weighted means.

    The scenes are walked in time order with the memory carried, as in training; a frame the sampler repeats to pad
    the last batches counts again (a handful per evaluation, identical for every model on the same scenes).
    """
    from gamead.data.loader import FrameDataset, SequenceSampler, collate_indexed
    from gamead.losses import compute_losses

    dataset = FrameDataset(data, scenes=scenes, cameras=model.needs_images)
    if len(dataset) == 0:
        raise ValueError(f"{data}: the held-out scenes hold no frames: {list(scenes)[:5]}")
    sampler = SequenceSampler(dataset, min(batch_size, len(dataset.scenes)), shuffle=False)
    model = model.eval()
    memory, count = None, 0
    sums: dict[str, float] = {}
    for items in sampler:
        batch = collate_indexed([(dataset[i], first) for i, first in items])
        out, memory = model(batch, memory)
        for key, value in compute_losses(out, batch, cfg).scalars().items():
            sums[key] = sums.get(key, 0.0) + value * len(items)
        count += len(items)
    return {key: total / count for key, total in sums.items()}


def evaluate(
    ckpt: str | os.PathLike,
    data: str | os.PathLike,
    out: str | os.PathLike,
    scenes: Sequence[str] | None = None,
    convention: Convention = "cumulative",
    batch_size: int = 8,
    progress: bool = True,
    nuscenes: tuple[str, str, str] | None = None,
    rescore: bool = True,
    risk_select: float | None = None,
) -> dict[str, Any]:
    """Evaluate checkpoint `ckpt` on the store `data`; write out/planning.npz and out/metrics.json; return metrics.

    Models with perception outputs (camera checkpoints) add motion, map and centre-distance detection metrics
    (`CameraSamples.metrics`); with `nuscenes` = (dataroot, version, split) of the nuScenes data the store was
    converted from, the devkit's detection too (`evaluate_camera_detection`). A stage-1 checkpoint (no planner) gets
    the perception metrics only, in out/metrics.json (no planning .npz). `rescore=False` switches the planner's
    collision-aware rescoring off (its chosen plan, and so RCES's history, is then the best-scoring mode as it is);
    the metrics record which.
    `risk_select` sets the weight of the risk-aware mode choice (PlannerConfig.risk_select; None: the checkpoint's).
    """
    from gamead.io import write_npz
    from gamead.metrics import planning
    from gamead.onnx_runtime import OnnxModel, load_model, set_postprocessing

    model, cfg, state = load_model(ckpt)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    if isinstance(model, OnnxModel):  # the file's graph takes its own batch size; onnxruntime picked its device
        batch_size, device = model.batch_size, "cpu"
    if model.planner is None:
        return _evaluate_perception_only(model, cfg, state, ckpt, data, out, scenes, batch_size, device, progress)
    set_postprocessing(model, rescore, risk_select, str(ckpt))  # PlannerConfig refuses a negative or NaN weight
    model = _placed(model, cfg, device)
    samples = CameraSamples()
    rows = run_model(model, data, scenes, batch_size, device, progress, samples.add, amp=cfg.train.amp)
    out = Path(out)
    write_npz(out / RESULTS_NPZ, **rows)
    inputs = planning.load_results(out / RESULTS_NPZ)
    result: dict[str, Any] = planning.evaluate_planning(inputs, convention=convention)
    result.update({"checkpoint": str(ckpt), "step": state.get("step"), "config": cfg.name, "data": str(data),
                   "rescore": rescore, "risk_select": model.planner.cfg.risk_select})  # fmt: skip
    if samples.map:
        result.update(samples.metrics())
        if nuscenes is not None:
            result["detection"] = evaluate_camera_detection(samples.detections, *nuscenes, out)
    planning.write_json(result, out / METRICS_JSON)
    return result


def _placed(model: Any, cfg: Any, device: str) -> Any:
    """place_model for a GameAD; an exported file (OnnxModel) runs where its session put it."""
    from gamead.onnx_runtime import OnnxModel

    return model if isinstance(model, OnnxModel) else place_model(model, cfg, device)


def _evaluate_perception_only(
    model: GameAD, cfg: Any, state: dict, ckpt: str | os.PathLike, data: str | os.PathLike, out: str | os.PathLike,
    scenes: Sequence[str] | None, batch_size: int, device: str, progress: bool,
) -> dict[str, Any]:  # fmt: skip
    from gamead.io import write_json

    result = {"checkpoint": str(ckpt), "step": state.get("step"), "config": cfg.name, "data": str(data), "stage": 1}
    result.update(evaluate_perception(_placed(model, cfg, device), data, scenes, batch_size, device, progress,
                                      amp=cfg.train.amp))  # fmt: skip
    write_json(result, Path(out) / METRICS_JSON)
    return result


def evaluate_perception(
    model: GameAD, data: str | os.PathLike, scenes: Sequence[str] | None = None, batch_size: int = 8,
    device: str = "cpu", progress: bool = False, amp: bool = False, max_range: float = 30.0,
    loss_cfg: Any = None,
) -> dict[str, Any]:  # fmt: skip
    """Detection AP by centre distance within `max_range` m (metrics.center_ap) and map AP (metrics.online_map) of a
    camera model, stage 1 or 2, on the store's `scenes` walked in time order with the memory carried. With the
    model's training config `loss_cfg`, also every loss term in the same pass ("loss": frame-weighted means over
    the batches that hold no padding repeat of the sampler; `heldout_loss` counts the repeats instead)."""
    from gamead.losses import compute_losses

    samples = CameraSamples(max_range=max_range)
    sums: dict[str, float] = {}
    count = [0]

    def on_batch(batch: Batch, out: Outputs, keep: list[int]) -> None:
        samples.add(batch, out, keep)
        if loss_cfg is not None and len(keep) == len(batch.scene_id):  # a padded batch would weigh repeats
            for key, value in compute_losses(out, batch, loss_cfg).scalars().items():
                sums[key] = sums.get(key, 0.0) + value * len(keep)
            count[0] += len(keep)

    run_model(model, data, scenes, batch_size, device, progress, on_batch, amp=amp)
    if not samples.map:
        raise ValueError(f"{data}: the model has no perception outputs (an object-mode checkpoint?)")
    metrics = samples.metrics()
    result = {key: metrics[key] for key in ("detection_ap", "detection_errors", "map")}
    if loss_cfg is not None:
        result["loss"] = {key: total / count[0] for key, total in sums.items()} if count[0] else {}
    return result


# --- camera mode: motion, map and detection samples -----------------------------------------------------------------


@dataclasses.dataclass
class CameraSamples:
    """Per-frame perception results of a model with perception outputs, gathered by `run_model`'s on_batch hook
    (frames without perception outputs are skipped).

    Attributes:
        motion: metrics.motion samples (the planner's agent tokens and their final-layer motion modes vs the GT
            agents with at least `min_points` points); empty for a model without a planner.
        map: metrics.online_map samples (decoded top-k polylines vs the GT polylines).
        detections: metrics.detection FrameDetections (decoded top-k boxes): for the devkit on converted nuScenes,
            and for the centre-distance AP against `gt`.
        gt: the frames' GT boxes as FrameDetections, with `gt_points` (N,) their point counts.
        detection_top_k: boxes kept per frame.
        max_range: metres around the ego within which the centre-distance AP counts boxes.
        min_points: GT agents with fewer points are not counted by the motion or detection metrics (the devkit
            drops GT boxes without a LiDAR point; the world's agents have none outside its perception square, where
            a highway scene labels traffic 400 m away that no camera model could forecast).
    """

    motion: list = dataclasses.field(default_factory=list)
    map: list = dataclasses.field(default_factory=list)
    detections: list = dataclasses.field(default_factory=list)
    gt: list = dataclasses.field(default_factory=list)
    gt_points: list = dataclasses.field(default_factory=list)
    detection_top_k: int = 300
    max_range: float = 30.0
    min_points: int = 1

    def add(self, batch: Batch, out: Outputs, keep: list[int]) -> None:
        """Record the kept slots of one batch (nothing when `out` holds no perception outputs)."""
        from gamead.metrics.detection import FrameDetections
        from gamead.metrics.motion import MotionSample
        from gamead.metrics.online_map import MapSample
        from gamead.perception.detection import decode_detections
        from gamead.perception.online_map import decode_map

        if out.perception is None:
            return
        det = decode_detections(out.perception.detection, self.detection_top_k)
        mp = decode_map(out.perception.map, top_k=out.perception.map.feature.shape[1])
        tokens = out.tokens
        cpu = lambda x: x.detach().float().cpu().numpy()  # noqa: E731
        for i in keep:
            agents, lines = batch.agent_mask[i], batch.map_mask[i]
            seen = agents & (batch.agent_num_points[i] >= self.min_points)
            if out.planner is not None and tokens is not None:
                self.motion.append(MotionSample(
                    cpu(tokens.agent_pos[i]), tokens.agent_class[i].cpu().numpy(), cpu(tokens.agent_confidence[i]),
                    cpu(out.planner.final.motion[i]), cpu(batch.agent_boxes[i, seen, :2]),
                    batch.agent_class[i, seen].numpy(), cpu(batch.agent_future[i, seen]),
                    batch.agent_future_mask[i, seen].numpy(),
                ))  # fmt: skip
            self.map.append(MapSample(
                cpu(mp.polylines[i]), mp.label[i].cpu().numpy(), cpu(mp.score[i]), cpu(batch.map_polylines[i, lines]),
                batch.map_class[i, lines].numpy(),
            ))  # fmt: skip
            self.detections.append(FrameDetections(
                batch.scene_id[i], int(batch.frame_index[i]), cpu(det.boxes[i]).astype(np.float64),
                cpu(det.velocity[i]).astype(np.float64), det.label[i].cpu().numpy(), cpu(det.score[i]),
                det.track_id[i].cpu().numpy(),
            ))  # fmt: skip
            self.gt.append(FrameDetections(
                batch.scene_id[i], int(batch.frame_index[i]), batch.agent_boxes[i, agents].numpy().astype(np.float64),
                batch.agent_velocity[i, agents].numpy().astype(np.float64), batch.agent_class[i, agents].numpy(),
                np.ones(int(agents.sum())), batch.agent_track_id[i, agents].numpy(),
            ))  # fmt: skip
            self.gt_points.append(batch.agent_num_points[i, agents].numpy())

    def metrics(self) -> dict[str, Any]:
        """{"motion": evaluate_motion(...) (with a planner), "map": evaluate_map(...), "detection_ap":
        evaluate_detection_ap(...) within `max_range`, "detection_errors": errors_by_range(...) in 10 m bands up to
        `max_range` (the share of GT boxes found within 4 m, depth and bearing errors)} (the devkit's detection is
        `evaluate_camera_detection`)."""
        from gamead.metrics.center_ap import RANGE_BANDS, errors_by_range, evaluate_detection_ap
        from gamead.metrics.motion import evaluate_motion
        from gamead.metrics.online_map import evaluate_map

        out: dict[str, Any] = {"motion": evaluate_motion(self.motion)} if self.motion else {}
        out["map"] = evaluate_map(self.map)
        frames = list(zip(self.detections, self.gt, self.gt_points))
        out["detection_ap"] = evaluate_detection_ap(frames, self.max_range, min_points=self.min_points)
        bands = (*(edge for edge in RANGE_BANDS if edge < self.max_range), self.max_range)
        out["detection_errors"] = errors_by_range(frames, bands, min_points=self.min_points)
        return out


def evaluate_camera_detection(
    detections: Sequence[Any], dataroot: str | os.PathLike, version: str, split: str, out: str | os.PathLike
) -> dict[str, Any]:
    """Decoded camera detections (metrics.detection.FrameDetections, canonical ego frame) through nuscenes-devkit:
    global results JSON at out/detection_results.json, DetectionEval on `split` into out/detection/. Returns mAP,
    NDS, per-class AP, TP errors and the classes present."""
    from nuscenes.nuscenes import NuScenes

    from gamead.metrics import detection as det

    nusc = NuScenes(version, str(dataroot), verbose=False)
    results = det.detection_results(nusc, detections, det.split_sample_tokens(nusc, split))
    path = det.write_results(results, Path(out) / "detection_results.json")
    summary = det.evaluate_detection(nusc, path, split, Path(out) / "detection")
    return {f.name: getattr(summary, f.name) for f in dataclasses.fields(summary) if f.name != "raw"}


def detection_by_range(
    checkpoint: str | os.PathLike, data: str | os.PathLike, scenes: Sequence[str], batch_size: int = 4
) -> dict[str, Any]:
    """A camera checkpoint's detection on `scenes`, each run in time order with its memory on the CPU (as
    `gamead eval` does): {"checkpoint", "step", "frames", "ap": {str(range): {"vehicle_AP", "AP_car", "num_gt"}} with
    the boxes within each band edge of center_ap.RANGE_BANDS counted, "bands": center_ap.errors_by_range over those
    bands, "seconds"}. Raises ValueError for a model without perception."""
    import time

    from gamead.checkpoint import model_from_checkpoint
    from gamead.metrics.center_ap import RANGE_BANDS, errors_by_range, evaluate_detection_ap

    model, _, state = model_from_checkpoint(checkpoint)
    if not model.needs_images:
        raise ValueError(f"{checkpoint}: not a camera model (no perception)")
    model.eval()
    samples = CameraSamples()
    start = time.perf_counter()
    with torch.no_grad():
        run_model(model, data, list(scenes), batch_size, "cpu", False, samples.add)
    frames = list(zip(samples.detections, samples.gt, samples.gt_points, strict=True))
    ap = {r: evaluate_detection_ap(frames, r) for r in RANGE_BANDS[1:]}
    return {
        "checkpoint": str(checkpoint), "step": int(state["step"]), "frames": len(frames),
        "ap": {str(r): {"vehicle_AP": a["vehicle_AP"], "AP_car": a["AP_car"], "num_gt": a["num_gt"]}
               for r, a in ap.items()},
        "bands": errors_by_range(frames, RANGE_BANDS),
        "seconds": time.perf_counter() - start,
    }  # fmt: skip
