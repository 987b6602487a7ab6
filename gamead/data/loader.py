"""Reading a record store for training: the frames as a Dataset, the streaming sequence sampler, the loader.

The sampler streams scenes: each of the batch slots walks one scene in time order and
`is_first` marks where a slot starts a new scene (its temporal memory must be reset). `IndexedDataset` and
`collate_indexed` turn the sampler's (index, is_first) items into Batches; `SkipFirst` resumes mid-epoch.
"""

from __future__ import annotations

import collections
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.utils.data

from gamead.data.store import (
    SCENE_META,
    SceneArrays,
    StoreError,
    check_scene_id,
    list_scenes,
    load_scene,
    read_dataset_meta,
    read_scene_meta,
    scene_complete,
)
from gamead.types import Batch, Frame, collate


class FrameDataset(torch.utils.data.Dataset):
    """The frames of a store, scene by scene in the given (default: sorted) order, time order within a scene.

    Attributes:
        root: the store directory.
        scenes: scene ids in dataset order.
        cameras: whether frames carry their CameraSet (images decoded on access).
        index: (scene_id, frame_index) of every item, scenes in order, time order within a scene.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        scenes: Sequence[str] | None = None,
        cameras: bool = True,
        cache_scenes: int = 32,
    ) -> None:
        self.root = Path(root)
        read_dataset_meta(self.root)
        self.scenes = list_scenes(self.root) if scenes is None else list(scenes)
        self.cameras = cameras
        self.index: list[tuple[str, int]] = []
        self._position: list[int] = []
        for scene_id in self.scenes:
            check_scene_id(scene_id)
            if not scene_complete(self.root, scene_id):
                raise StoreError(f"{self.root / scene_id}: not a complete scene (no {SCENE_META})")
            meta = read_scene_meta(self.root / scene_id)
            self.index += [(scene_id, int(i)) for i in meta["frame_index"]]
            self._position += list(range(meta["num_frames"]))
        self._cache: collections.OrderedDict[str, SceneArrays] = collections.OrderedDict()
        self._cache_size = max(1, cache_scenes)

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> Frame:
        if not 0 <= i < len(self.index):
            raise IndexError(f"FrameDataset: index {i} out of range for {len(self.index)} frames")
        scene_id = self.index[i][0]
        return self._scene(scene_id).frame(self._position[i], self.cameras)

    def _scene(self, scene_id: str) -> SceneArrays:
        """The scene's arrays from a small LRU cache (streaming reads a few scenes at once, frame by frame)."""
        if scene_id in self._cache:
            self._cache.move_to_end(scene_id)
            return self._cache[scene_id]
        scene = load_scene(self.root, scene_id)
        self._cache[scene_id] = scene
        while len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return scene


def _scene_runs(index: Sequence[tuple[str, int]]) -> list[range]:
    """Dataset positions of each scene: consecutive runs of equal scene_id in `index`."""
    runs: list[range] = []
    start = 0
    for i in range(1, len(index) + 1):
        if i == len(index) or index[i][0] != index[start][0]:
            runs.append(range(start, i))
            start = i
    return runs


def _greedy_split(order: Sequence[int], sizes: Sequence[int], bins: int) -> list[list[int]]:
    """Assign items (in `order`) to `bins` bins, each to the bin with the smallest total so far (ties: lowest bin)."""
    totals = [0] * bins
    out: list[list[int]] = [[] for _ in range(bins)]
    for item in order:
        b = min(range(bins), key=lambda j: (totals[j], j))
        out[b].append(item)
        totals[b] += sizes[item]
    return out


class SequenceSampler(torch.utils.data.Sampler):
    """Streaming batches: each of the `batch_size` slots walks whole scenes in time order.

    Per epoch the scene order is shuffled with (seed, epoch) (the same on every rank), scenes are split across ranks
    (disjoint, balanced by frame count) and then across the slots of a rank (balanced likewise). Every rank yields the
    same number of batches: the longest slot stream over all ranks. A slot whose stream is shorter is padded by
    walking its rank's scenes again from the start (whole scenes, in time order, truncated at the end), so within an
    epoch every frame of the rank is visited once, plus those padding repeats.

    Each batch is a list of `batch_size` items (dataset index, is_first); is_first is True exactly where the slot
    starts a scene (always at the first batch of an epoch).
    """

    def __init__(
        self,
        dataset: Any,
        batch_size: int,
        shuffle: bool = True,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
    ) -> None:
        if batch_size < 1:
            raise ValueError(f"SequenceSampler: batch_size: expected >= 1, got {batch_size}")
        if world_size < 1 or not 0 <= rank < world_size:
            raise ValueError(
                f"SequenceSampler: rank/world_size: expected 0 <= rank < world_size, got {rank}/{world_size}"
            )
        self.runs = _scene_runs(dataset.index)
        if len(self.runs) < world_size:
            raise ValueError(f"SequenceSampler: expected at least world_size={world_size} scenes, got {len(self.runs)}")
        self.batch_size, self.shuffle, self.seed = batch_size, shuffle, seed
        self.rank, self.world_size = rank, world_size
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose scene order the next iteration uses."""
        self.epoch = int(epoch)

    def _plan(self) -> tuple[list[list[list[int]]], int]:
        """Scenes per (rank, slot) for this epoch, and the common number of batches."""
        order = list(range(len(self.runs)))
        if self.shuffle:
            order = np.random.default_rng([self.seed, self.epoch]).permutation(len(self.runs)).tolist()
        sizes = [len(r) for r in self.runs]
        ranks = _greedy_split(order, sizes, self.world_size)
        slots = [_greedy_split(scenes, sizes, self.batch_size) for scenes in ranks]
        num_batches = max(sum(sizes[s] for s in slot) for rank_slots in slots for slot in rank_slots)
        return slots, num_batches

    def _slot_stream(self, own: list[int], rank_scenes: list[int], slot: int, length: int) -> list[tuple[int, bool]]:
        """The slot's scenes walked in time order, padded to `length` by its rank's scenes from position `slot`."""
        stream = [(i, j == 0) for s in own for j, i in enumerate(self.runs[s])]
        k = slot
        while len(stream) < length:
            run = self.runs[rank_scenes[k % len(rank_scenes)]]
            stream += [(i, j == 0) for j, i in enumerate(run)]
            k += 1
        return stream[:length]

    def __len__(self) -> int:
        return self._plan()[1]

    def __iter__(self) -> Iterator[list[tuple[int, bool]]]:
        slots, num_batches = self._plan()
        rank_slots = slots[self.rank]
        rank_scenes = [s for slot in rank_slots for s in slot]
        streams = [self._slot_stream(own, rank_scenes, b, num_batches) for b, own in enumerate(rank_slots)]
        for t in range(num_batches):
            yield [stream[t] for stream in streams]


def collate_indexed(items: list[tuple[Frame, bool]]) -> Batch:
    """Collate (frame, is_first) pairs into a Batch (gamead.types.collate with is_first)."""
    return collate([frame for frame, _ in items], is_first=[bool(first) for _, first in items])


class IndexedDataset(torch.utils.data.Dataset):
    """Wraps a frame dataset so that a sampler item (index, is_first) gives (frame, is_first)."""

    def __init__(self, dataset: FrameDataset) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, item: tuple[int, bool]) -> tuple[Frame, bool]:
        index, first = item
        return self.dataset[index], first


class SkipFirst(torch.utils.data.Sampler):
    """A batch sampler that leaves out the first `skip` batches of another (resume mid-epoch)."""

    def __init__(self, sampler: SequenceSampler, skip: int) -> None:
        self.sampler, self.skip = sampler, skip

    def __iter__(self) -> Iterator[list[tuple[int, bool]]]:
        for i, items in enumerate(self.sampler):
            if i >= self.skip:
                yield items

    def __len__(self) -> int:
        return max(0, len(self.sampler) - self.skip)


def make_loader(
    dataset: FrameDataset,
    batch_size: int,
    shuffle: bool = True,
    seed: int = 0,
    num_workers: int = 0,
    rank: int = 0,
    world_size: int = 1,
) -> torch.utils.data.DataLoader:
    """A DataLoader of streaming Batches (SequenceSampler + collate_indexed). Call `loader.batch_sampler.set_epoch`."""
    sampler = SequenceSampler(dataset, batch_size, shuffle=shuffle, seed=seed, rank=rank, world_size=world_size)
    return torch.utils.data.DataLoader(
        IndexedDataset(dataset),
        batch_sampler=sampler,
        num_workers=num_workers,
        collate_fn=collate_indexed,
        persistent_workers=False,
    )
