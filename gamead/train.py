"""The training loop: single process or torchrun DDP, streaming batches that carry the memory, exact resume.

SparseDrive's training and streaming recipe: AdamW (weight decay 1e-3), cosine schedule with linear warm-up (ratio
1/3), gradient clipping at 25, autocast on CUDA (bf16; off on CPU). Each batch slot walks whole scenes in time order
(gamead.data.loader.SequenceSampler); the planner memory is carried from one batch to the next, detached, and reset per
slot at a scene start. TensorBoard scalars and a tqdm bar; an atomic checkpoint every N steps holds the model,
optimizer, scheduler, step, torch RNG states, the sampler position (epoch, batch), the memory and the config, all as
plain tensors / dicts / lists / numbers so that `torch.load(weights_only=True)` reads it (gamead/checkpoint.py).
`--resume` continues exactly: on CPU the resumed run's losses equal an uninterrupted run's bit for bit
(tests/test_train.py).

Reruns never lie: an out directory that holds a run is refused unless `resume` (continue it) or `overwrite` (start
again) is asked for. On resume the checkpoint's config wins, except a new step target (>= the step reached: the run is
extended and the cosine schedule spans the new target); a changed batch size or seed is refused. At each checkpoint
the loss log is written before the checkpoint, and a resume keeps only the log's steps up to the checkpoint's, so a
kill between the two writes leaves neither a gap nor a duplicate.

DDP: when WORLD_SIZE > 1 (torchrun), gloo on CPU and NCCL on CUDA; each rank walks its own scenes; rank 0 writes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import torch

from gamead.checkpoint import (
    CHECKPOINT,
    RESUME_KEYS,
    ArrayAnchors,
    checkpoint_config,
    checkpoint_state,
    initialise_weights,
    load_checkpoint,
)
from gamead.config import ExperimentConfig, TrainConfig
from gamead.device import autocast, compile_model
from gamead.io import save_torch, tree_differences, write_json
from gamead.losses import compute_losses
from gamead.model import GameAD, build_model, place_model
from gamead.outputs import Memory
from gamead.types import Batch, Frame
from gamead.workers import holds_lock

CONFIG_JSON = "config.json"
LOSS_LOG = "losses.json"
TENSORBOARD = "tb"


@dataclasses.dataclass
class TrainResult:
    """What a training call returns.

    Attributes:
        losses: per-step scalar terms of the steps this call ran (rank 0's).
        step: the step count reached.
        checkpoint: path of the last checkpoint.
    """

    losses: list[dict[str, float]]
    step: int
    checkpoint: Path


# --- distributed --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Dist:
    """Process placement. Attributes: rank, world_size, local_rank, device."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: str = "cpu"

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def setup_distributed() -> Dist:
    """Read torchrun's environment; start a process group when WORLD_SIZE > 1 (gloo on CPU, NCCL on CUDA)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    cuda = torch.cuda.is_available()
    if world <= 1:
        return Dist(device="cuda" if cuda else "cpu")
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if not torch.distributed.is_initialized():
        torch.distributed.init_process_group(backend="nccl" if cuda else "gloo")
    if cuda:
        torch.cuda.set_device(local)
    return Dist(rank=rank, world_size=world, local_rank=local, device=f"cuda:{local}" if cuda else "cpu")


# --- schedule, anchors, data --------------------------------------------------------------------------------------


def lr_factor(step: int, total: int, warmup: int, warmup_ratio: float, min_ratio: float) -> float:
    """Linear warm-up from `warmup_ratio` to 1 over `warmup` steps, then cosine from 1 to `min_ratio` at `total`."""
    if warmup > 0 and step < warmup:
        return warmup_ratio + (1.0 - warmup_ratio) * step / warmup
    span = max(1, total - warmup)
    progress = min(1.0, (step - warmup) / span)
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def load_or_compute_anchors(cfg: ExperimentConfig, data: str | os.PathLike, progress: bool = True) -> Any:
    """The config's anchors file, else DATA/anchors.npz, else k-means anchors of the training data (gamead.data.anchors
    falls back to its data-free defaults for groups without samples)."""
    from gamead.data import anchors as anchors_mod

    if cfg.anchors:
        return anchors_mod.load_anchors(cfg.anchors)
    cached = Path(data) / "anchors.npz"
    if cached.is_file():
        return anchors_mod.load_anchors(cached)
    return anchors_mod.compute_anchors(data, seed=cfg.train.seed, progress=progress)


def stream_batches(
    dataset: Any, sampler: Any, epoch: int, position: int, num_workers: int = 0
) -> Iterator[tuple[int, int, Batch]]:
    """Endless (epoch, batch index within the epoch, Batch), starting at batch `position` of `epoch`."""
    from gamead.data.loader import IndexedDataset, SkipFirst, collate_indexed

    while True:
        sampler.set_epoch(epoch)
        loader = torch.utils.data.DataLoader(
            IndexedDataset(dataset),
            batch_sampler=SkipFirst(sampler, position),
            num_workers=num_workers,
            collate_fn=collate_indexed,
        )
        for i, batch in enumerate(loader, start=position):
            yield epoch, i, batch
        epoch, position = epoch + 1, 0


# --- the loop -----------------------------------------------------------------------------------------------------


@holds_lock(lambda a: a["out"], "train")
def train(
    cfg: ExperimentConfig, data: str | os.PathLike, out: str | os.PathLike, resume: bool = False,
    scenes: Sequence[str] | None = None, anchors: Any = None, progress: bool = True, stop_after: int | None = None,
    init: str | os.PathLike | None = None, overwrite: bool = False, steps: int | None = None,
    batch_size: int | None = None, seed: int | None = None, config_given: bool = True,
) -> TrainResult:  # fmt: skip
    """Train `cfg` on the store at `data` (its `scenes`, default all), writing checkpoints and logs under `out`.

    An `out` that already holds a run (checkpoint.pt or losses.json) is refused unless `resume` or `overwrite`.
    `resume` continues from `out/checkpoint.pt` when it exists: its config wins over `cfg`, except an explicit `steps`
    target >= the step reached (the run is extended: the schedule then spans `steps`); an explicit `batch_size` or
    `seed` other than the checkpoint's is refused. `overwrite` removes the old run's checkpoint, logs and TensorBoard
    files and starts again. On a fresh run `steps`, `batch_size` and `seed` (when given) replace cfg's. `stop_after`
    ends the call after that many steps with a checkpoint, as an interruption would (the schedule still spans
    cfg.train.steps). `init` (camera mode, fresh runs): a stage-1 checkpoint whose perception weights start a stage-2
    run. A resume refuses other data than the checkpoint's (its `data` record) and, with `config_given`, a `cfg` other
    than the checkpoint's (a caller that only names the run passes config_given=False).
    """
    from gamead.data.loader import FrameDataset, SequenceSampler

    dist = setup_distributed()
    out = Path(out)
    ckpt_path = out / CHECKPOINT
    cfg, state, change = _start(cfg, out, resume, overwrite, init, (steps, batch_size, seed), dist, config_given)
    tc = cfg.train
    torch.manual_seed(tc.seed)
    if anchors is None and state is None:
        anchors = load_or_compute_anchors(cfg, data, progress)
    model = build_model(cfg, ArrayAnchors(state["model"]) if state is not None else anchors)
    model = place_model(model, cfg, dist.device)  # channels_last backbone on CUDA (camera.backbone.channels_last)
    if state is None:
        initialise_weights(model, init)
    optimizer = torch.optim.AdamW(model.parameter_groups(tc.lr), lr=tc.lr, weight_decay=tc.weight_decay)
    factor = lambda s: lr_factor(s, tc.steps, tc.warmup_steps, tc.warmup_ratio, tc.min_lr_ratio)  # noqa: E731
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
    dataset = FrameDataset(data, scenes=scenes, cameras=model.needs_images)
    trained_on = data_record(dataset)
    if state is not None:
        check_resumed_data(state, trained_on, ckpt_path)
    cfg = _camera_store(cfg, dataset, data, fresh=state is None, report=dist.is_main and progress)
    sampler = SequenceSampler(dataset, tc.batch_size, shuffle=True, seed=tc.seed, rank=dist.rank,
                              world_size=dist.world_size)  # fmt: skip
    step, epoch, position, memory = 0, 0, 0, model.empty_memory(tc.batch_size, dist.device)
    if state is not None:
        step, epoch, position, memory = _restore(state, model, optimizer, scheduler, dist)
        if change:
            _follow_schedule(optimizer, scheduler, factor)
    net = compile_model(_wrap_ddp(model, dist), dist.device, tc.compile)  # train.compile; shares model's weights
    if dist.is_main:
        out.mkdir(parents=True, exist_ok=True)
        write_json(cfg.to_dict(), out / CONFIG_JSON)
    history = _read_history(out, step) if state is not None else []
    losses = _run_steps(net, model, optimizer, scheduler, cfg, dataset, sampler, dist, out,
                        (step, epoch, position, memory), history, progress, stop_after, trained_on)  # fmt: skip
    return TrainResult(losses=losses, step=int(losses[-1]["step"]) if losses else step, checkpoint=ckpt_path)


def _camera_store(cfg: ExperimentConfig, dataset: Any, data: str | os.PathLike, fresh: bool,
                  report: bool) -> ExperimentConfig:  # fmt: skip
    """A camera config needs a store with images, and a fresh run adopts the store's image size (the config then
    records the size it was trained at); object configs pass unchanged."""
    if cfg.mode != "camera" or not len(dataset):
        return cfg
    first = dataset[0]
    if first.cameras is None:
        raise ValueError(f"--data {data}: its frames have no camera images, which the camera config "
                         f"{cfg.name!r} reads; record the store with `gamead record --cameras` (or convert it "
                         "with cameras), or train an object-mode config")  # fmt: skip
    return with_store_image_size(cfg, first, report) if fresh else cfg


def data_record(dataset: Any) -> dict[str, Any]:
    """What a checkpoint records of the data it was trained on: the store's path, its scenes and a fingerprint (the
    sha256 of dataset.json, the scene ids and each scene's scene.json and frames file size: cheap for a store of
    images, and different for another recording), so that a resume on another store is refused."""
    import hashlib

    from gamead.data.store import DATASET_META, FRAMES_FILE, SCENE_META

    root = Path(dataset.root)
    meta = root / DATASET_META
    digest = hashlib.sha256(meta.read_bytes() if meta.is_file() else b"")
    for scene in dataset.scenes:
        info, frames = root / scene / SCENE_META, root / scene / FRAMES_FILE
        digest.update(scene.encode() + b"\0" + (info.read_bytes() if info.is_file() else b""))
        digest.update(str(frames.stat().st_size if frames.is_file() else -1).encode())
    return {"path": str(dataset.root), "scenes": len(dataset.scenes), "fingerprint": digest.hexdigest()[:16]}


def check_resumed_data(state: dict[str, Any], now: dict[str, Any], path: Path) -> None:
    """Refuse a resume on other data (`now`, data_record's) than the checkpoint's (a checkpoint from before the
    record passes)."""
    saved = state.get("data")
    if not isinstance(saved, dict) or "fingerprint" not in saved:
        return
    if now["fingerprint"] != saved["fingerprint"]:
        raise ValueError(f"--data {now['path']} ({now['scenes']} scenes): {path} was trained on {saved['path']} "
                         f"({saved['scenes']} scenes), another store or scene list; resume with that --data, or "
                         "pass --overwrite to start again")  # fmt: skip


def check_resumed_config(given: ExperimentConfig, saved: ExperimentConfig, path: Path) -> None:
    """Refuse a resume asked with another model config than the checkpoint's (--config, --baseline, --off, --stage):
    the checkpoint's config wins on a resume, so a different one would be silently ignored. The step count, batch
    size and seed have their own rule (resumed_config); the image size follows the store (with_store_image_size)."""
    ignore = {"train.steps", "train.batch_size", "train.seed", "camera.image_width", "camera.image_height"}
    differs = [k for k in tree_differences(saved.to_dict(), given.to_dict()) if k not in ignore]
    if differs:
        raise ValueError(f"--resume: {path} was trained with another config (differs in: {', '.join(differs[:6])}); "
                         "resume without --config / --baseline / --off / --stage, or use another --out")  # fmt: skip


def with_store_image_size(cfg: ExperimentConfig, frame: Frame, say: bool = False) -> ExperimentConfig:
    """A camera config with camera.image_width x image_height of the store's images (`frame`'s cameras).

    The model reads images of any size, so nothing else would notice a store at another size than the config's; but
    the checkpoint's config is what the closed loop, the Bench2Drive agent and `gamead export` render and trace at,
    so it must say the size the model was trained on."""
    if frame.cameras is None:
        return cfg
    height, width = frame.cameras.images.shape[1:3]
    if (width, height) == (cfg.camera.image_width, cfg.camera.image_height):
        return cfg
    if say:
        print(f"train: camera.image_width x image_height {cfg.camera.image_width} x {cfg.camera.image_height} -> "
              f"{width} x {height}, the store's images")  # fmt: skip
    return cfg.replace(camera__image_width=int(width), camera__image_height=int(height))


# --- run identity: what an out directory holds and what a resume may change ---------------------------------------


def _start(
    cfg: ExperimentConfig,
    out: Path,
    resume: bool,
    overwrite: bool,
    init: str | os.PathLike | None,
    overrides: tuple[int | None, int | None, int | None],
    dist: Dist,
    config_given: bool = True,
) -> tuple[ExperimentConfig, dict[str, Any] | None, str]:
    """Every check before any work: (the run's config, the checkpoint state to resume or None, what a resume changed).

    `overrides` = the explicit (steps, batch_size, seed). Clears `out` when `overwrite`.
    """
    check_train_config(_with_overrides(cfg, *overrides).train)
    check_out(out, resume, overwrite)
    ckpt_path = out / CHECKPOINT
    state = load_checkpoint(ckpt_path, RESUME_KEYS) if resume and ckpt_path.is_file() else None
    change = ""
    if state is not None:
        if config_given:
            check_resumed_config(cfg, checkpoint_config(state, ckpt_path), ckpt_path)
        cfg, change = resumed_config(state, ckpt_path, *overrides)
        if change and dist.is_main:
            print(f"resume: {change}", flush=True)
    else:
        cfg = _with_overrides(cfg, *overrides)
        if init is not None:
            load_checkpoint(init)  # a clear error for a file that is not a gamead checkpoint
    if overwrite and dist.is_main:
        clear_run(out)
    return cfg, state, change


def check_train_config(tc: TrainConfig) -> None:
    """Reject step counts and sizes below 1 (a run of 0 steps would name a checkpoint it never wrote)."""
    for field, flag in (("steps", "--steps"), ("batch_size", "--batch-size"), ("checkpoint_every", None),
                        ("log_every", None)):  # fmt: skip
        value = getattr(tc, field)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            name = f"train.{field}" + (f" ({flag})" if flag else "")
            raise ValueError(f"{name}: expected an integer >= 1, got {value!r}")


def check_out(out: Path, resume: bool, overwrite: bool) -> None:
    """Refuse to start a fresh run over one that `out` already holds, unless `overwrite`."""
    if resume and overwrite:
        raise ValueError("--resume and --overwrite: pick one (continue the run in OUT, or start it again)")
    if resume or overwrite:
        return
    held = describe_run(out)
    if held:
        raise FileExistsError(f"{out}: holds {held}; pass --resume to continue it or --overwrite to start again")


def describe_run(out: Path) -> str:
    """What run `out` holds, in words ("a finished run (checkpoint.pt at step 200 of 200)"), or "" when none."""
    if (out / CHECKPOINT).is_file():
        try:
            state = load_checkpoint(out / CHECKPOINT)
            step, total = int(state["step"]), int(state["config"]["train"]["steps"])
        except (ValueError, TypeError, KeyError):
            return f"a run ({CHECKPOINT})"
        kind = "a finished run" if step >= total else "an unfinished run"
        return f"{kind} ({CHECKPOINT} at step {step} of {total})"
    if (out / LOSS_LOG).is_file():
        return f"a run's {LOSS_LOG} (no {CHECKPOINT})"
    return ""


def clear_run(out: Path) -> None:
    """Remove what a run wrote in `out` (checkpoint, config, loss log, TensorBoard files) before it starts again."""
    for name in (CHECKPOINT, CONFIG_JSON, LOSS_LOG):
        (out / name).unlink(missing_ok=True)
    shutil.rmtree(out / TENSORBOARD, ignore_errors=True)


def resumed_config(
    state: dict[str, Any], path: Path, steps: int | None, batch_size: int | None, seed: int | None
) -> tuple[ExperimentConfig, str]:
    """The checkpoint's config with an explicitly asked step target, and a line saying what changed ("" if nothing).

    The target must be >= the step reached; a batch size or seed other than the checkpoint's is refused, because the
    carried memory and the sampler position depend on them.
    """
    saved = checkpoint_config(state, path)
    for flag, field, asked in (("--batch-size", "batch_size", batch_size), ("--seed", "seed", seed)):
        have = getattr(saved.train, field)
        if asked is not None and asked != have:
            raise ValueError(
                f"{flag} {asked}: {path} was trained with train.{field} {have}, and the carried memory and the "
                f"sampler position depend on it; resume without {flag}, or pass --overwrite to start again"
            )
    if steps is None or steps == saved.train.steps:
        return saved, ""
    reached = int(state["step"])
    if steps < reached:
        raise ValueError(
            f"--steps {steps}: {path} is already at step {reached}; pass --steps >= {reached} to continue it, or "
            "--overwrite to start again"
        )
    change = f"train.steps {saved.train.steps} -> {steps} (the cosine schedule now spans {steps} steps)"
    return saved.replace(train__steps=steps), change


def _with_overrides(
    cfg: ExperimentConfig, steps: int | None, batch_size: int | None, seed: int | None
) -> ExperimentConfig:
    given = {"train__steps": steps, "train__batch_size": batch_size, "train__seed": seed}
    return cfg.replace(**{key: value for key, value in given.items() if value is not None})


def _follow_schedule(
    optimizer: torch.optim.Optimizer, scheduler: torch.optim.lr_scheduler.LRScheduler, factor: Callable[[int], float]
) -> None:
    """Set the restored optimizer's learning rates to the (changed) schedule's value at the step reached."""
    for group, base in zip(optimizer.param_groups, scheduler.base_lrs, strict=True):
        group["lr"] = base * factor(scheduler.last_epoch)


def _restore(
    state: dict[str, Any],
    model: GameAD,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    dist: Dist,
) -> tuple[int, int, int, Memory]:
    model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    scheduler.load_state_dict(state["scheduler"])
    torch.set_rng_state(state["rng"]["torch"])
    if "cuda" in state["rng"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["rng"]["cuda"])
    memory = model.memory_from_state(_to_device(state["memory"], dist.device))
    return int(state["step"]), int(state["epoch"]), int(state["position"]), memory


def _to_device(obj: Any, device: str) -> Any:
    if torch.is_tensor(obj):
        return obj.to(device)
    if isinstance(obj, dict):
        return {k: _to_device(v, device) for k, v in obj.items()}
    return obj


def _wrap_ddp(model: GameAD, dist: Dist) -> torch.nn.Module:
    if dist.world_size <= 1:
        return model
    ids = [dist.local_rank] if dist.device.startswith("cuda") else None
    return torch.nn.parallel.DistributedDataParallel(model, device_ids=ids, find_unused_parameters=True)


def _read_history(out: Path, step: int) -> list[dict[str, float]]:
    """The loss log's entries up to `step` (the checkpoint's): the log is written first, so it may be ahead."""
    path = out / LOSS_LOG
    if not path.is_file():
        return []
    try:
        history = json.loads(path.read_text())
        return [record for record in history if int(record["step"]) <= step]
    except (json.JSONDecodeError, TypeError, KeyError) as err:
        raise ValueError(f"{path}: not a gamead loss log (a JSON list of records with a step; {err})") from err


def _run_steps(
    net: torch.nn.Module,
    model: GameAD,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    cfg: ExperimentConfig,
    dataset: Any,
    sampler: Any,
    dist: Dist,
    out: Path,
    start: tuple[int, int, int, Memory],
    history: list[dict[str, Any]],
    progress: bool,
    stop_after: int | None = None,
    trained_on: dict[str, Any] | None = None,
) -> list[dict[str, float]]:
    """The optimisation loop from `start` = (step, epoch, batch position, memory) to cfg.train.steps; each checkpoint
    records `trained_on` (data_record) as its `data`."""
    from tqdm import tqdm

    tc = cfg.train
    step, epoch, position, memory = start
    writer = _writer(out) if dist.is_main else None
    bar = tqdm(total=tc.steps, initial=step, disable=not (progress and dist.is_main), desc="train", unit="step")
    batches = stream_batches(dataset, sampler, epoch, position, tc.num_workers)
    ran: list[dict[str, Any]] = []
    model.train()
    end = tc.steps if stop_after is None else min(tc.steps, step + stop_after)
    while step < end:
        epoch, index, batch = next(batches)
        terms, memory = _step(net, optimizer, scheduler, cfg, batch.to(dist.device), memory, dist)
        step, position = step + 1, index + 1
        record = {"step": step, "lr": scheduler.get_last_lr()[0], **terms}
        ran.append(record)
        history.append(record)
        bar.update(1)
        bar.set_postfix(loss=f"{terms['total']:.3f}")
        if writer is not None and (step % tc.log_every == 0 or step == tc.steps):
            for key, value in record.items():
                if key != "step":
                    writer.add_scalar(f"train/{key}", value, step)
        if dist.is_main and (step % tc.checkpoint_every == 0 or step == end):
            write_json(history, out / LOSS_LOG)  # first: a resume cuts the log back to the checkpoint's step
            state = checkpoint_state(model, optimizer, scheduler, step, epoch, position, memory, cfg)
            save_torch({**state, "data": trained_on}, out / CHECKPOINT)
    bar.close()
    if writer is not None:
        writer.close()
    return ran


def _writer(out: Path) -> Any:
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(out / TENSORBOARD))


def _step(
    net: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    cfg: ExperimentConfig,
    batch: Batch,
    memory: Memory,
    dist: Dist,
) -> tuple[dict[str, float], Memory]:
    """One optimisation step; returns the scalar terms and the detached memory for the next batch."""
    with autocast(dist.device, cfg.train.amp):
        out, memory = net(batch, memory)
        terms = compute_losses(out, batch, cfg)
    if not torch.isfinite(terms.total):
        raise FloatingPointError(f"train: non-finite loss {terms.scalars()} at scenes {batch.scene_id}")
    optimizer.zero_grad(set_to_none=True)
    terms.total.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.train.grad_clip)
    optimizer.step()
    scheduler.step()
    scalars = terms.scalars()
    scalars["grad_norm"] = float(grad_norm)
    return scalars, memory.detach()
