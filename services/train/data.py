"""Stream training samples from WebDataset-style shards.

The shards are plain tars of ``{key}.jpg`` + ``{key}.json`` (``shared.shards``),
so no ``webdataset`` dependency is needed. ``ShardStream`` is a torch
``IterableDataset``: each epoch it permutes the shards with the seed, gives
every (DDP rank, DataLoader worker) pair its own shards, shuffles samples in a
bounded buffer, decodes the JPEG, reads the label and, for training,
augments.

Choices where the paper is silent (written down here, as docs/design.md asks):
- **Train/validation split** by MoCap pose: a sample is in validation when a
  hash of its ``mocap`` id and frame falls below ``val_fraction``. All views of
  one 3D pose are thus on the same side, so validation never sees a training
  pose from another angle. A label without a ``mocap`` entry is split by its
  sample key.
- **Worker split:** with at least as many shards as (ranks x workers), whole
  shards go round-robin to the workers; with fewer, every worker reads all
  shards and keeps every n-th sample, so no worker idles and no sample is
  seen twice in an epoch.
- **Mixing:** a shuffling stream reads up to ``INTERLEAVE_SHARDS`` of its
  shards at once and draws each next sample from one of them at random, in
  proportion to their sizes (``interleave``), before the shuffle buffer. A
  run on several sources (lifted real photos and synthetic shards) thus sees
  all of them in every batch; read one shard after the other, the batches
  came in runs from one source, so batch norm's batch statistics followed the
  source while its running averages, used at test time, mixed them.
- **Bad data** never stops a run: an unreadable shard, a sample with a
  missing part, an undecodable JPEG or a label of the wrong shape is skipped
  and counted (``ShardStream.error_counts``), across worker processes.
- **Augmentation** (training only): ``services.train.augment``; then the
  class is re-assigned from the augmented 3D pose.
- **Soft targets** (``soft_label_px`` > 0) for lifted real photos
  (``services.train.lift``; a label with a ``lifted`` entry): after
  augmentation, the target is a distribution over the classes,
  ``clustering.soft_class_targets`` of the photo's 2D pose, rather than one
  class: many classes have nearly the same mean 2D pose, and a photo has no 3D
  pose to choose among them. Other samples get their one class (``target``
  one-hot).
- **Images** come out RGB, (3, 220, 220) uint8; the model normalises.
"""

from __future__ import annotations

import os
import signal
import zlib
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from itertools import chain
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from services.train.augment import NO_AUGMENT, Augment, augment_sample
from services.train.labels import in_split, parse_label, sample_id

from shared.camera import CROP_SIZE
from shared.clustering import PoseClasses, assign_nearest, flatten_poses, soft_class_targets
from shared.errors import DataSourceError, InvalidInputError
from shared.shards import decode_jpeg, iter_shard, list_shards

ERROR_KINDS = ("bad_shard", "bad_sample", "bad_image", "bad_label")
_MAX_SLOTS = 256  # (rank-local) DataLoader workers that can report errors
SPLITS = ("train", "val", "all")
#: Shards a shuffling stream reads at once, mixed sample by sample (``interleave``).
INTERLEAVE_SHARDS = 16


def resolve_shards(paths: Sequence[str | os.PathLike]) -> list[Path]:
    """The complete shards of the given folders and shard files, in the order given (a folder's sorted by name).

    A folder stands for all its shards; a ``*.tar`` file for itself (to train
    on part of a folder). Raises DataSourceError when nothing is given, a path
    is missing, or a folder holds no shard.
    """
    if not paths:
        raise DataSourceError("shards", "no shard directory given")
    found: list[Path] = []
    for path in paths:
        path = Path(path)
        if path.is_file() and path.suffix == ".tar":
            found.append(path)
            continue
        if not path.exists():
            raise DataSourceError(str(path), "shard directory does not exist")
        if not path.is_dir():
            raise DataSourceError(str(path), "neither a shard directory nor a .tar shard")
        shards = list_shards(path)
        if not shards:
            raise DataSourceError(str(path), "shard directory holds no *.tar shard")
        found.extend(shards)
    return found


def interleave(streams: Iterable[tuple[float, Iterator]], rng: np.random.Generator, cycle: int) -> Iterator:
    """The items of several iterators, mixed at random, at most ``cycle`` of them open at once.

    streams: (weight > 0, iterator) pairs, opened lazily in order. Each next
    item comes from one of the open iterators, drawn with probability
    proportional to its weight (for shards, their size in bytes, so that they
    drain at about the same rate); an exhausted one makes room for the next.
    Every item of every iterator comes out exactly once, and each iterator's
    items keep their order.
    """
    pending = iter(streams)
    active: list[tuple[float, Iterator]] = []
    while True:
        while len(active) < cycle and (stream := next(pending, None)) is not None:
            active.append(stream)
        if not active:
            return
        weights = np.array([w for w, _ in active], np.float64)
        i = int(rng.choice(len(active), p=weights / weights.sum()))
        try:
            yield next(active[i][1])
        except StopIteration:
            active.pop(i)


def _size(path: Path) -> int:
    """A shard's weight in ``interleave``: its size in bytes (1 when unreadable: ``iter_shard`` counts it)."""
    try:
        return max(path.stat().st_size, 1)
    except OSError:
        return 1


def dist_rank() -> tuple[int, int]:
    """(rank, world size) of this process under torch.distributed, else (0, 1)."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


class ShardStream(IterableDataset):
    """Samples of a split of some shards, as dicts of tensors.

    Each item: ``image`` (3, 220, 220) uint8 RGB; ``pose_2d`` (14, 2) float32
    px; ``pose_3d`` (14, 3) float32 mm; ``visible`` (14,) bool; ``label``
    int64 class (-1 without classes); ``id`` str.

    ``set_epoch(epoch, skip_batches, batch_size)`` fixes the shard order and
    shuffle of the next pass, and skips the batches of that epoch a resumed
    run has already consumed (before decoding them). The skip is exact for a
    DataLoader with in-order workers as long as no worker has run dry.
    """

    def __init__(self, shards: Sequence[Path], split: str = "train", val_fraction: float = 0.05,
                 classes: PoseClasses | None = None, augment: Augment = NO_AUGMENT,
                 shuffle_buffer: int = 0, seed: int = 0, include_ids: set[str] | None = None,
                 rank: int | None = None, world_size: int | None = None, soft_label_px: float = 0.0) -> None:
        super().__init__()
        if split not in SPLITS:
            raise InvalidInputError(f"split must be one of {SPLITS}, got {split!r}")
        self.shards = [Path(s) for s in shards]
        self.split, self.val_fraction = split, val_fraction
        self.classes, self.augment = classes, augment
        # The class centres, flattened once (``clustering.assign_classes`` per sample, without the copy).
        self._centres = flatten_poses(classes.means_3d) if classes is not None else None
        if soft_label_px < 0:
            raise InvalidInputError(f"soft_label_px must be >= 0, got {soft_label_px}")
        self.soft_label_px = soft_label_px if classes is not None else 0.0
        self.shuffle_buffer, self.seed = shuffle_buffer, seed
        self.include_ids = include_ids
        self.epoch, self.skip_batches, self.batch_size = 0, 0, 1
        # Read in the main process: a worker process may not see the process group.
        default_rank, default_world = dist_rank()
        self.rank = default_rank if rank is None else rank
        self.world_size = default_world if world_size is None else world_size
        # Shared memory, so that DataLoader worker processes can report what they skipped.
        self._errors = torch.zeros(_MAX_SLOTS, len(ERROR_KINDS), dtype=torch.int64).share_memory_()

    def set_epoch(self, epoch: int, skip_batches: int = 0, batch_size: int = 1) -> None:
        self.epoch, self.skip_batches, self.batch_size = epoch, skip_batches, batch_size

    def error_counts(self) -> dict[str, int]:
        """Skipped items so far, by kind (summed over workers and epochs)."""
        totals = self._errors.sum(dim=0).tolist()
        return {kind: int(n) for kind, n in zip(ERROR_KINDS, totals)}

    def _worker(self) -> tuple[int, int, int, int]:
        """(global worker index, global worker count, local role, local slot) of this process.

        A resumed loader must serve batch ``skip_batches`` first, but a
        DataLoader always starts with its worker 0; so local worker w plays
        the part (the shards, shuffle and position) of worker
        (w + skip_batches) mod n of the uninterrupted run.
        """
        info = get_worker_info()
        local, nlocal = (info.id, info.num_workers) if info is not None else (0, 1)
        role = (local + self.skip_batches) % nlocal
        return self.rank * nlocal + role, self.world_size * nlocal, role, local % _MAX_SLOTS

    def _raw(self, worker: int, workers: int, slot: int) -> Iterator[tuple[Path, str, bytes, dict]]:
        """The (shard, key, jpeg, label) entries of this worker's part of the split."""
        order = np.random.default_rng([self.seed, self.epoch]).permutation(len(self.shards))
        shards = [self.shards[i] for i in order] if self.shuffle_buffer > 0 else self.shards
        by_shard = len(shards) >= workers
        mine = shards[worker::workers] if by_shard else shards
        streams = (self._entries(shard, slot, count=by_shard or worker == 0) for shard in mine)
        if self.shuffle_buffer > 0:
            # The same draw in every worker: without whole shards each, they must see one order.
            entries = interleave(zip(map(_size, mine), streams), np.random.default_rng([self.seed, self.epoch, 3]),
                                 INTERLEAVE_SHARDS)
        else:
            entries = chain.from_iterable(streams)
        n = 0
        for shard, key, jpeg, label in entries:
            if not in_split(label, key, self.split, self.val_fraction):
                continue
            if self.include_ids is not None and sample_id(shard, key) not in self.include_ids:
                continue
            n += 1
            if by_shard or (n - 1) % workers == worker:
                yield shard, key, jpeg, label

    def _entries(self, shard: Path, slot: int, count: bool) -> Iterator[tuple[Path, str, bytes, dict]]:
        """The entries of one shard; its skipped items are counted at its end when ``count``
        (all workers read every shard when there are fewer shards than workers: one counts)."""
        counter: Counter = Counter()
        for key, jpeg, label in iter_shard(shard, counter):
            yield shard, key, jpeg, label
        if count:
            self._count(slot, counter)

    def _count(self, slot: int, counter: dict[str, int]) -> None:
        for kind, n in counter.items():
            self._errors[slot, ERROR_KINDS.index(kind)] += n

    def _shuffled(self, entries: Iterator, worker: int) -> Iterator:
        if self.shuffle_buffer <= 1:
            yield from entries
            return
        rng = np.random.default_rng([self.seed, self.epoch, worker, 1])
        buf: list = []
        for entry in entries:
            if len(buf) < self.shuffle_buffer:
                buf.append(entry)
                continue
            i = int(rng.integers(len(buf)))
            buf[i], entry = entry, buf[i]
            yield entry
        rng.shuffle(buf)
        yield from buf

    def __iter__(self) -> Iterator[dict]:
        worker, workers, role, slot = self._worker()
        nlocal = workers // self.world_size
        # Batches b < skip_batches with b % nlocal == role were this worker's.
        skip = max(0, -(-(self.skip_batches - role) // nlocal)) * self.batch_size
        for shard, key, jpeg, label in self._shuffled(self._raw(worker, workers, slot), worker):
            try:
                arrays = parse_label(label)
            except InvalidInputError:
                self._count(slot, {"bad_label": 1})
                continue
            # Skip after the (cheap) label check and before the JPEG decode; a bad
            # JPEG inside the skipped part shifts the resume point by one sample.
            if skip > 0:
                skip -= 1
                continue
            item = self._decode(sample_id(shard, key), jpeg, *arrays, slot, lifted="lifted" in label)
            if item is not None:
                yield item

    def _decode(self, sid: str, jpeg: bytes, pose_2d: np.ndarray, pose_3d: np.ndarray, visible: np.ndarray,
                slot: int, lifted: bool = False) -> dict | None:
        try:
            image = decode_jpeg(jpeg)
        except ValueError:
            self._count(slot, {"bad_image": 1})
            return None
        if image.shape[:2] != (CROP_SIZE, CROP_SIZE):
            self._count(slot, {"bad_image": 1})
            return None
        if self.augment != NO_AUGMENT:
            rng = np.random.default_rng([self.seed, self.epoch, zlib.crc32(sid.encode()), 2])
            image, pose_2d, pose_3d, visible, _ = augment_sample(image, pose_2d, pose_3d, visible,
                                                                 self.augment, rng)
        cls = int(assign_nearest(flatten_poses(pose_3d[None]), self._centres)[0]) if self._centres is not None else -1
        rgb = np.ascontiguousarray(image[:, :, ::-1].transpose(2, 0, 1))
        item = {"image": torch.from_numpy(rgb), "pose_2d": torch.from_numpy(pose_2d),
                "pose_3d": torch.from_numpy(pose_3d), "visible": torch.from_numpy(visible),
                "label": torch.tensor(cls, dtype=torch.int64), "id": sid}
        if self.soft_label_px > 0:
            if lifted:
                target = soft_class_targets(pose_2d, visible, self.classes, self.soft_label_px)
            else:
                target = np.zeros(self.classes.num_classes, np.float32)
                target[cls] = 1.0
            item["target"] = torch.from_numpy(target)
        return item


def leave_sigterm(_worker_id: int) -> None:
    """A data worker ignores SIGTERM: it is the training process's to act on (``fit`` checkpoints, then
    stops), and a kill of the whole process group would otherwise end the workers, and the run with them,
    first. The workers still end with the loader or their parent."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def make_loader(stream: ShardStream, batch_size: int, num_workers: int, drop_last: bool,
                generator: torch.Generator | None = None) -> DataLoader:
    """A DataLoader over a stream (in-order workers, which the resume skip relies on).

    Pass a ``generator`` so that creating the loader's iterator does not draw
    from the global torch RNG (which a resumed run restores).
    """
    return DataLoader(stream, batch_size=batch_size, num_workers=num_workers, drop_last=drop_last,
                      persistent_workers=False, pin_memory=torch.cuda.is_available(), worker_init_fn=leave_sigterm,
                      generator=generator if generator is not None else torch.Generator().manual_seed(0))
