"""The training loop: single process or torchrun DDP, streaming batches that carry the memory, exact resume.

REFERENCE section 1 "Training" / "Streaming": AdamW (weight decay 1e-3), cosine schedule with linear warm-up (ratio
1/3), gradient clipping at 25, autocast on CUDA (bf16; off on CPU). Each batch slot walks whole scenes in time order
(gamead.data.store.SequenceSampler); the planner memory is carried from one batch to the next, detached, and reset per
slot at a scene start. TensorBoard scalars and a tqdm bar; an atomic checkpoint every N steps holds the model,
optimizer, scheduler, step, torch RNG states, the sampler position (epoch, batch), the memory and the config, all as
plain tensors / dicts / lists / numbers so that `torch.load(weights_only=True)` reads it. `--resume` continues
exactly: on CPU the resumed run's losses equal an uninterrupted run's bit for bit (tests/test_train.py).

DDP: when WORLD_SIZE > 1 (torchrun), gloo on CPU and NCCL on CUDA; each rank walks its own scenes; rank 0 writes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import torch

from gamead.config import ExperimentConfig
from gamead.io import save_torch, write_json
from gamead.losses import compute_camera_losses, compute_losses
from gamead.model import GameAD, build_model
from gamead.types import Batch

CHECKPOINT = "checkpoint.pt"
CONFIG_JSON = "config.json"
LOSS_LOG = "losses.json"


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


class _Indexed(torch.utils.data.Dataset):
    """Sampler item (index, is_first) -> (frame, is_first)."""

    def __init__(self, dataset: Any) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, item: tuple[int, bool]) -> tuple[Any, bool]:
        return self.dataset[item[0]], item[1]


class _SkipFirst(torch.utils.data.Sampler):
    """A batch sampler that leaves out the first `skip` batches of another (resume mid-epoch)."""

    def __init__(self, sampler: torch.utils.data.Sampler, skip: int) -> None:
        self.sampler, self.skip = sampler, skip

    def __iter__(self) -> Iterator[list[tuple[int, bool]]]:
        for i, items in enumerate(self.sampler):
            if i >= self.skip:
                yield items

    def __len__(self) -> int:
        return max(0, len(self.sampler) - self.skip)


def stream_batches(
    dataset: Any, sampler: Any, epoch: int, position: int, num_workers: int = 0
) -> Iterator[tuple[int, int, Batch]]:
    """Endless (epoch, batch index within the epoch, Batch), starting at batch `position` of `epoch`."""
    from gamead.data.store import collate_indexed

    while True:
        sampler.set_epoch(epoch)
        loader = torch.utils.data.DataLoader(
            _Indexed(dataset),
            batch_sampler=_SkipFirst(sampler, position),
            num_workers=num_workers,
            collate_fn=collate_indexed,
        )
        for i, batch in enumerate(loader, start=position):
            yield epoch, i, batch
        epoch, position = epoch + 1, 0


# --- checkpoints --------------------------------------------------------------------------------------------------


def checkpoint_state(
    model: GameAD,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    step: int,
    epoch: int,
    position: int,
    memory: Any,
    cfg: ExperimentConfig,
) -> dict[str, Any]:
    """Everything a resume needs, as weights_only-loadable plain containers."""
    rng = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        rng["cuda"] = torch.cuda.get_rng_state_all()
    return {
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "step": step,
        "epoch": epoch,
        "position": position,
        "rng": rng,
        "memory": memory.to_state(),
        "config": cfg.to_dict(),
    }


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """torch.load with weights_only=True; names the file when it is missing or unreadable."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise ValueError(f"{path}: not a readable gamead checkpoint ({err})") from err


def model_from_checkpoint(path: str | os.PathLike) -> tuple[GameAD, ExperimentConfig, dict[str, Any]]:
    """Rebuild the model of a checkpoint (anchors come from its buffers) and load its weights."""
    state = load_checkpoint(path)
    cfg = ExperimentConfig.from_dict(state["config"])
    model = build_model(cfg, _ArrayAnchors(state["model"]))
    model.load_state_dict(state["model"])
    return model, cfg, state


@dataclasses.dataclass
class _ArrayAnchors:
    """Anchor arrays taken from a state dict's planner buffers."""

    state: dict[str, torch.Tensor]

    @property
    def motion(self) -> Any:
        return self.state["planner.motion_anchors"].numpy()

    @property
    def planning(self) -> Any:
        return self.state["planner.plan_anchors"].numpy()


# --- the loop -----------------------------------------------------------------------------------------------------


def _autocast(device: str, enabled: bool) -> Any:
    cuda = device.startswith("cuda")
    return torch.autocast("cuda" if cuda else "cpu", dtype=torch.bfloat16, enabled=enabled and cuda)


def train(
    cfg: ExperimentConfig,
    data: str | os.PathLike,
    out: str | os.PathLike,
    resume: bool = False,
    scenes: Sequence[str] | None = None,
    anchors: Any = None,
    progress: bool = True,
    stop_after: int | None = None,
    init: str | os.PathLike | None = None,
) -> TrainResult:
    """Train `cfg` on the store at `data` (its `scenes`, default all), writing checkpoints and logs under `out`.

    `resume` continues from `out/checkpoint.pt` when it exists (its config wins). `stop_after` ends the call after
    that many steps with a checkpoint, as an interruption would (the schedule still spans cfg.train.steps).
    `init` (camera mode, fresh runs): a stage-1 checkpoint whose perception weights start a stage-2 run.
    """
    from gamead.data.store import FrameDataset, SequenceSampler

    dist = setup_distributed()
    out = Path(out)
    ckpt_path = out / CHECKPOINT
    state = load_checkpoint(ckpt_path) if resume and ckpt_path.is_file() else None
    if state is not None:
        cfg = ExperimentConfig.from_dict(state["config"])
    tc = cfg.train
    torch.manual_seed(tc.seed)
    if anchors is None and state is None:
        anchors = load_or_compute_anchors(cfg, data, progress)
    model = build_model(cfg, _ArrayAnchors(state["model"]) if state is not None else anchors).to(dist.device)
    if cfg.mode == "camera" and state is None:
        from gamead.perception.sparse_perception import initialise_weights

        initialise_weights(model, cfg.camera, init)
    elif init is not None and state is None:
        raise ValueError(f"train: init is for camera mode (stage 2 from stage 1), got mode {cfg.mode!r}")
    params = model.parameter_groups(tc.lr) if cfg.mode == "camera" else model.parameters()
    optimizer = torch.optim.AdamW(params, lr=tc.lr, weight_decay=tc.weight_decay)
    factor = lambda s: lr_factor(s, tc.steps, tc.warmup_steps, tc.warmup_ratio, tc.min_lr_ratio)  # noqa: E731
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
    dataset = FrameDataset(data, scenes=scenes, cameras=cfg.mode == "camera")
    sampler = SequenceSampler(dataset, tc.batch_size, shuffle=True, seed=tc.seed, rank=dist.rank,
                              world_size=dist.world_size)  # fmt: skip
    step, epoch, position, memory = 0, 0, 0, model.empty_memory(tc.batch_size, dist.device)
    if state is not None:
        step, epoch, position, memory = _restore(state, model, optimizer, scheduler, dist)
    net = _wrap_ddp(model, dist)
    if dist.is_main:
        out.mkdir(parents=True, exist_ok=True)
        write_json(cfg.to_dict(), out / CONFIG_JSON)
    history = _read_history(out) if state is not None else []
    losses = _run_steps(net, model, optimizer, scheduler, cfg, dataset, sampler, dist, out,
                        (step, epoch, position, memory), history, progress, stop_after)  # fmt: skip
    return TrainResult(losses=losses, step=losses[-1]["step"] if losses else step, checkpoint=ckpt_path)


def _restore(
    state: dict[str, Any], model: GameAD, optimizer: Any, scheduler: Any, dist: Dist
) -> tuple[int, int, int, Any]:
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


def _read_history(out: Path) -> list[dict[str, float]]:
    path = out / LOSS_LOG
    return json.loads(path.read_text()) if path.is_file() else []


def _run_steps(
    net: torch.nn.Module,
    model: GameAD,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    cfg: ExperimentConfig,
    dataset: Any,
    sampler: Any,
    dist: Dist,
    out: Path,
    start: tuple[int, int, int, Any],
    history: list[dict[str, float]],
    progress: bool,
    stop_after: int | None = None,
) -> list[dict[str, float]]:
    """The optimisation loop from `start` = (step, epoch, batch position, memory) to cfg.train.steps."""
    from tqdm import tqdm

    tc = cfg.train
    step, epoch, position, memory = start
    writer = _writer(out) if dist.is_main else None
    bar = tqdm(total=tc.steps, initial=step, disable=not (progress and dist.is_main), desc="train", unit="step")
    batches = stream_batches(dataset, sampler, epoch, position, tc.num_workers)
    ran: list[dict[str, float]] = []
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
            save_torch(checkpoint_state(model, optimizer, scheduler, step, epoch, position, memory, cfg),
                       out / CHECKPOINT)  # fmt: skip
            write_json(history, out / LOSS_LOG)
    bar.close()
    if writer is not None:
        writer.close()
    return ran


def _writer(out: Path) -> Any:
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(out / "tb"))


def _step(
    net: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    cfg: ExperimentConfig,
    batch: Batch,
    memory: Any,
    dist: Dist,
) -> tuple[dict[str, float], Any]:
    """One optimisation step; returns the scalar terms and the detached memory for the next batch."""
    with _autocast(dist.device, cfg.train.amp):
        out, memory = net(batch, memory)
        if cfg.mode == "camera":
            terms = compute_camera_losses(out, batch, cfg)
        else:
            terms = compute_losses(out, batch, cfg.planner.plan_modes, cfg.loss)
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
