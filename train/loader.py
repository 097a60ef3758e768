"""Training data: curated shards (and plain stereo folders) as seeded, resumable streams of samples.

The samples are cropped and augmented (:mod:`train.augment`) WebDataset samples.

Every sample that leaves a stream is a dict of tensors::

    left, right   (3, H, W) float32, RGB 0–255 (the model normalises)
    disparity     (1, H, W) float32 px of the left image (of the pair as stored), 0 where not supervised
    valid         (1, H, W) bool, the supervised pixels
    key           str, the sample key
    worker        int, the logical reader that produced it (see "Resume")
    position      (P,) int64, the reader's stream position *after* this sample

Curated samples are decoded by :func:`stereo_data_engine.output.shards.decode_sample`
(the exact 16-bit decode; never webdataset's image decoders), then the
supervision mask is built from the flags (:class:`SupervisionConfig`), then
:func:`~train.augment.augment_pair` crops and augments.

Streams are infinite: each reader loops over epochs. Epoch ``e``
permutes the shard list with a seed shared by every rank, then splits it by node
(``islice`` by rank, webdataset's ``split_by_node`` rule) and by DataLoader worker
(``split_by_worker``'s rule), so the readers of an epoch see disjoint shards that
together cover the set; within a reader, samples pass a seeded shuffle buffer.
A reader needs at least one shard per epoch: ``shards >= world_size × workers``.

Resume (exact). Everything random is a pure function of ``(seed, epoch, rank,
worker, index)``: the shard order, the shuffle buffer's RNG, and each sample's
crop and augmentation RNG. A reader's position is ``(epoch, index)``; a stream
started at a position replays the raw (undecoded) samples of that epoch up to
``index`` (read, not decoded: at most one epoch of that reader's bytes) and goes
on exactly as the uninterrupted stream would. The DataLoader
hands out batches round-robin over its workers, each batch from one worker, so
:class:`StreamState` records every worker's last position and the worker due
next; a restarted loader *rotates* its workers' logical ids so that the worker
due next is asked first. Resuming needs the same shards, seed, batch size,
number of workers and world size (checked by the trainer).

Horizontal flips are not offered. Flipping a stereo pair needs the eyes swapped
(new left = flip(right), new right = flip(left)), and the label must then be
the disparity of the *right* view, which curated shards do not have (the
teacher labels the left view only). Warping the left label to the right view
leaves occlusion holes and sub-pixel errors, so such a "flip" would train on
wrong labels. A vertical flip of both eyes keeps rows, ``x`` and so every
disparity exact; it is available (``vflip_prob``, off by default, as upside-down
scenes are unnatural).
"""

from __future__ import annotations

import functools
import glob
import hashlib
import os
import warnings
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path
from typing import Iterator, NamedTuple, Sequence

import cv2
import numpy as np
import torch
import webdataset as wds
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from stereo_data_engine.output.sample_format import MaskFlag
from stereo_data_engine.mapio import KITTI_DISP_SCALE, MAP_EXTENSIONS, find_map, read_map
from stereo_data_engine.output.sample_format import SampleDecodeError, decode_sample

from .augment import DEFAULT_CROP, AugmentConfig, augment_pair
from .holdout import Holdout

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")

# Tags that keep the random streams of one seed apart.
_ORDER, _SHUFFLE, _AUGMENT, _MIX = 1, 2, 3, 4


def derive_seed(*parts: int) -> int:
    """A 64-bit seed from non-negative integers (order matters)."""
    if any(p < 0 for p in parts):
        raise ValueError(f"seed parts must be non-negative, got {parts}")
    return int(np.random.SeedSequence(list(parts)).generate_state(1, np.uint64)[0])


# --- supervision ------------------------------------------------------------------------
@dataclass(frozen=True)
class SupervisionConfig:
    """Which pixels of a curated sample are supervised (``MaskFlag`` bits of ``mask.png``).

    The base set is teacher-valid (bit 1) with a finite positive label.
    - ``use_consistency``: keep only normal-consistent pixels (bit 2) when the
      sample's normal check ran (metadata ``normal_check == "done"``); a sample
      whose check was skipped keeps every teacher-valid pixel.
    - ``use_lr``: keep only left-right-consistent pixels (bit 8) when the teacher
      ran that check (metadata ``lr_consistent_fraction`` not null; for metadata
      without that key, when any pixel carries bit 8).
    - ``supervise_sky``: sky pixels (bit 4) are supervised at the stored
      pair's infinity disparity, the sample's ``sky_disparity_px`` (0 for a
      parallel or calibrated rig, plus ``disp_shift_px`` when the right view
      was shifted: the paper's zero-disparity rule, in the pair as stored),
      and only where that value is known; sky of converged/unknown footage
      (``sky_disparity_px`` null) is never supervised. Off, no sky is
      supervised. Either way sky never carries the teacher's value.

    Sky-undecided pixels (bit 16: the sky heuristic could not tell a ceiling,
    a wall or overcast sky from sky) are never supervised. Crops and pads keep
    every pixel's ``x`` (the loader never resizes), so the sky value needs no
    rescaling.
    """

    use_consistency: bool = True
    use_lr: bool = True
    supervise_sky: bool = True


def _flag(flags: np.ndarray, bit: MaskFlag) -> np.ndarray:
    return (flags & np.uint8(bit)) != 0


def normal_check_done(meta: dict) -> bool:
    """Whether the sample's normal-consistency check ran (older metadata: inferred
    from ``consistent_fraction``, null exactly when it was skipped)."""
    if "normal_check" in meta:
        return meta["normal_check"] == "done"
    return meta.get("consistent_fraction") is not None


def lr_check_done(meta: dict, flags: np.ndarray) -> bool:
    """Whether the teacher ran a left-right check on this sample."""
    if "lr_consistent_fraction" in meta:
        return meta["lr_consistent_fraction"] is not None
    return bool(_flag(flags, MaskFlag.LR_CONSISTENT).any())


def supervision_target(
    disparity: np.ndarray, flags: np.ndarray, meta: dict, cfg: SupervisionConfig = SupervisionConfig()
) -> tuple[np.ndarray, np.ndarray]:
    """Decoded label + flags -> (target, valid).

    Args:
        disparity: float32 (H, W) from ``decode_sample``: NaN = no label; at
            sky the sample's ``sky_disparity_px``, NaN when unknown.
        flags: uint8 (H, W) :class:`MaskFlag` bits.
        meta: the sample's JSON metadata.
    Returns:
        target float32 (H, W), 0 where not supervised; valid bool (H, W).
    """
    if disparity.shape != flags.shape:
        raise ValueError(f"disparity {disparity.shape} and flags {flags.shape} differ in shape")
    labelled = np.isfinite(disparity) & (disparity > 0)
    valid = _flag(flags, MaskFlag.TEACHER_VALID) & labelled
    if cfg.use_consistency and normal_check_done(meta):
        valid &= _flag(flags, MaskFlag.NORMAL_CONSISTENT)
    if cfg.use_lr and lr_check_done(meta, flags):
        valid &= _flag(flags, MaskFlag.LR_CONSISTENT)
    sky = _flag(flags, MaskFlag.SKY)
    valid &= ~sky  # bit 4 takes precedence over bit 1
    if cfg.supervise_sky:
        # decode_sample put the known infinity disparity there, NaN where unknown.
        valid |= sky & np.isfinite(disparity) & (disparity >= 0)
    valid &= ~_flag(flags, MaskFlag.SKY_UNDECIDED)
    target = np.where(valid, disparity, np.float32(0.0)).astype(np.float32)
    return target, valid


def to_tensors(key: str, left: np.ndarray, right: np.ndarray, target: np.ndarray, valid: np.ndarray) -> dict:
    """Arrays (H, W, 3)/(H, W) -> the sample dict of tensors (channels first)."""
    return {
        "left": torch.from_numpy(np.ascontiguousarray(left.transpose(2, 0, 1), dtype=np.float32)),
        "right": torch.from_numpy(np.ascontiguousarray(right.transpose(2, 0, 1), dtype=np.float32)),
        "disparity": torch.from_numpy(np.ascontiguousarray(target[None], dtype=np.float32)),
        "valid": torch.from_numpy(np.ascontiguousarray(valid[None], dtype=bool)),
        "key": key,
    }


# --- streams and their positions --------------------------------------------------------
class Reader(NamedTuple):
    """One logical reader: a rank's DataLoader worker (worker 0 of 1 without workers)."""

    rank: int
    world_size: int
    worker: int
    num_workers: int


def _take_every(src, offset: int, step: int):
    """webdataset's split_by_node / split_by_worker rule, with the split given explicitly."""
    return islice(src, offset, None, step) if step > 1 else iter(src)


@dataclass
class StreamState:
    """The data position of one rank's loader: every logical worker's next position
    and the worker whose batch comes next (DataLoader order is round-robin)."""

    num_workers: int
    positions: list = field(default_factory=list)  # per logical worker: list[int] or None
    next_worker: int = 0

    def __post_init__(self) -> None:
        if self.num_workers < 1:
            raise ValueError("num_workers counts logical workers (1 without DataLoader workers)")
        if not self.positions:
            self.positions = [None] * self.num_workers
        if len(self.positions) != self.num_workers:
            raise ValueError(f"{len(self.positions)} positions for {self.num_workers} workers")

    def update(self, batch: dict) -> None:
        """Record a consumed batch (call once per batch, in order)."""
        workers = batch["worker"]
        w = int(workers[-1])
        if int(workers[0]) != w:
            raise RuntimeError("a batch mixes DataLoader workers; batching must happen inside the workers")
        self.positions[w] = [int(v) for v in batch["position"][-1].tolist()]
        self.next_worker = (w + 1) % self.num_workers

    def to_dict(self) -> dict:
        return {"num_workers": self.num_workers, "positions": self.positions, "next_worker": self.next_worker}

    @staticmethod
    def from_dict(data: dict) -> "StreamState":
        return StreamState(int(data["num_workers"]), [None if p is None else list(p) for p in data["positions"]],
                           int(data["next_worker"]))


class StereoStream(IterableDataset):
    """An infinite, seeded, resumable stream of training samples (module doc).

    Subclasses implement :meth:`reader_samples`; this class maps DataLoader
    workers onto logical readers and tags samples with their positions.
    """

    position_size = 2  # (epoch, index)

    def __init__(self) -> None:
        super().__init__()
        self._state: StreamState | None = None

    def resume(self, state: StreamState | None) -> "StereoStream":
        """Start the next iteration from ``state`` (None: from the beginning)."""
        self._state = state
        return self

    def fingerprint(self) -> str:
        """Identifies the data the positions refer to (checked on resume)."""
        raise NotImplementedError

    def reader_samples(self, reader: Reader, start: tuple[int, ...]) -> Iterator[tuple[dict, tuple[int, ...]]]:
        """(sample, position after it) for one reader, from position ``start``, forever."""
        raise NotImplementedError

    def iterate(self, worker: int = 0, num_workers: int = 1) -> Iterator[dict]:
        """The samples of DataLoader worker ``worker`` of ``num_workers`` on this rank."""
        rank, world_size, _, _ = wds.utils.pytorch_worker_info()
        state = self._state
        if state is not None and state.num_workers != num_workers:
            raise RuntimeError(
                f"the data position was saved with {state.num_workers} loader workers, this loader has "
                f"{num_workers}; resume with the same number of workers"
            )
        logical = (worker + (state.next_worker if state else 0)) % num_workers
        start = tuple(state.positions[logical]) if state and state.positions[logical] is not None else None
        reader = Reader(rank, world_size, logical, num_workers)
        for sample, position in self.reader_samples(reader, start or (0,) * self.position_size):
            sample["worker"] = logical
            sample["position"] = torch.tensor(position, dtype=torch.int64)
            yield sample

    def __iter__(self) -> Iterator[dict]:
        info = get_worker_info()
        return self.iterate(info.id, info.num_workers) if info is not None else self.iterate(0, 1)


def expand_shards(urls: str | Sequence[str]) -> list[str]:
    """Shard URLs from brace patterns (``shard-{000000..000009}.tar``, ``::``-joined
    lists), globs, directories (their ``shard-*.tar``) or URLs.

    Local paths must exist; remote URLs (``scheme://``, ``pipe:``) are passed to
    webdataset as they are. Raises ``FileNotFoundError`` naming the pattern
    when nothing matches or a listed local shard is missing.
    """
    patterns = [urls] if isinstance(urls, str) else list(urls)
    out: list[str] = []
    for pattern in patterns:
        listed, missing = wds.shardlists.expand_urls(str(pattern)), []
        for url in listed:
            if ("://" in url and not url.startswith("file://")) or url.startswith("pipe:"):
                out.append(url)
                continue
            path = os.path.expanduser(url.removeprefix("file://"))
            if any(ch in path for ch in "*?["):
                out.extend(sorted(glob.glob(path)))
            elif os.path.isdir(path):
                out.extend(sorted(str(p) for p in Path(path).glob("shard-*.tar")))
            elif os.path.isfile(path):
                out.append(path)
            else:
                missing.append(path)
        if missing:
            raise FileNotFoundError(
                f"{len(missing)} of {len(listed)} shards do not exist, e.g. {missing[0]} (from {pattern!r})"
            )
    if not out:
        raise FileNotFoundError(f"no shards match {urls!r}")
    return out


def _on_side(holdout: Holdout, held_out: bool, raw: dict) -> bool:
    return holdout.keep(raw["__key__"], held_out)


class CuratedShards(StereoStream):
    """Curated shards (``sde curate`` output) as a training stream (module doc).

    Args:
        urls: anything :func:`expand_shards` accepts.
        supervision: which pixels are supervised.
        augment: crop and augmentation.
        shuffle_buffer: samples held by each reader's shuffle buffer (0 = off);
            raw samples, so budget about the encoded size of a sample each.
        seed: non-negative.
        skip_broken: skip (with a warning) samples that do not decode instead of raising.
        holdout: a split by source or shot (:class:`train.holdout.Holdout`): the stream
            takes only the held-out samples (``held_out`` True: validation) or only the
            others (training). Filtered on the sample key, before any decode.
    """

    def __init__(
        self,
        urls: str | Sequence[str],
        *,
        supervision: SupervisionConfig = SupervisionConfig(),
        augment: AugmentConfig = AugmentConfig(),
        shuffle_buffer: int = 256,
        seed: int = 0,
        skip_broken: bool = False,
        holdout: Holdout | None = None,
        held_out: bool = False,
    ) -> None:
        super().__init__()
        if seed < 0 or shuffle_buffer < 0:
            raise ValueError("seed and shuffle_buffer must be >= 0")
        self.urls = expand_shards(urls)
        self.supervision, self.augment = supervision, augment
        self.shuffle_buffer, self.seed, self.skip_broken = shuffle_buffer, seed, skip_broken
        self.holdout, self.held_out = holdout, held_out

    def fingerprint(self) -> str:
        split = "" if self.holdout is None else f"\n{self.holdout.digest()}:{self.held_out}"
        return hashlib.sha256(("\n".join(self.urls) + split).encode()).hexdigest()[:16]

    def epoch_shards(self, epoch: int) -> list[str]:
        """The shard order of an epoch, the same on every rank and worker."""
        order = np.random.default_rng(derive_seed(self.seed, _ORDER, epoch)).permutation(len(self.urls))
        return [self.urls[i] for i in order]

    def raw_epoch(self, reader: Reader, epoch: int):
        """The raw (undecoded) webdataset samples of one reader's epoch, shuffled."""
        pipeline = wds.WebDataset(
            self.epoch_shards(epoch),
            shardshuffle=False,  # the epoch order above is already a seeded permutation
            nodesplitter=functools.partial(_take_every, offset=reader.rank, step=reader.world_size),
            workersplitter=functools.partial(_take_every, offset=reader.worker, step=reader.num_workers),
            seed=self.seed,
            empty_check=False,  # an empty reader is reported below, with the reason
        )
        if self.holdout is not None:
            pipeline = pipeline.select(functools.partial(_on_side, self.holdout, self.held_out))
        if self.shuffle_buffer:
            seed = derive_seed(self.seed, _SHUFFLE, epoch, reader.rank, reader.worker)
            pipeline = pipeline.shuffle(self.shuffle_buffer, initial=self.shuffle_buffer, seed=seed)
        return pipeline

    def prepare(self, raw: dict, rng: np.random.Generator) -> dict:
        """Raw webdataset sample -> the training sample dict (module doc)."""
        decoded = decode_sample(raw)
        target, valid = supervision_target(decoded["disparity"], decoded["flags"], decoded["meta"], self.supervision)
        return to_tensors(decoded["key"], *augment_pair(decoded["left"], decoded["right"], target, valid,
                                                        self.augment, rng))

    def reader_samples(self, reader: Reader, start: tuple[int, ...]) -> Iterator[tuple[dict, tuple[int, ...]]]:
        epoch, skip = start
        while True:
            count = 0
            for index, raw in enumerate(self.raw_epoch(reader, epoch)):
                count += 1
                if index < skip:  # replaying to the saved position: no decode
                    continue
                rng = np.random.default_rng(derive_seed(self.seed, _AUGMENT, epoch, reader.rank, reader.worker, index))
                try:
                    sample = self.prepare(raw, rng)
                except (SampleDecodeError, ValueError) as exc:
                    if not self.skip_broken:
                        raise
                    warnings.warn(f"skipping a sample of {raw.get('__url__', '?')}: {exc}", stacklevel=2)
                    continue
                yield sample, (epoch, index + 1)
            if count == 0:
                raise RuntimeError(
                    f"reader {reader.worker} of rank {reader.rank} got no samples in epoch {epoch}: "
                    f"{len(self.urls)} shard(s) for {reader.world_size} rank(s) x {reader.num_workers} worker(s); "
                    "every reader needs a non-empty shard (use fewer --num-workers or more shards)"
                )
            if skip > count:
                raise RuntimeError(
                    f"the saved data position ({epoch}, {skip}) is past the end of that epoch ({count} samples): "
                    "the shards changed since the checkpoint"
                )
            epoch, skip = epoch + 1, 0


# --- plain stereo folders ---------------------------------------------------------------
def _read_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{path}: not a readable image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


class StereoFolderDataset(torch.utils.data.Dataset):
    """A stereo set on disk (e.g. a synthetic one) with left-view ground truth::

        ROOT/left/NAME.png|jpg   ROOT/right/NAME.png|jpg   ROOT/disparity/NAME.pfm|png|npy

    Disparity files are read with :func:`stereo_data_engine.mapio.read_map`:
    PFM as float, PNG as 16-bit ``code / png_scale`` (KITTI: 256, code 0 =
    no label), NPY as a plain array. Every finite positive value is supervised.
    ``dataset[i]`` gives the decoded arrays; :meth:`stream` the training stream.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        left: str = "left",
        right: str = "right",
        disparity: str = "disparity",
        png_scale: float = KITTI_DISP_SCALE,
    ) -> None:
        self.root = Path(root)
        dirs = {name: self.root / sub for name, sub in (("left", left), ("right", right), ("disparity", disparity))}
        for name, d in dirs.items():
            if not d.is_dir():
                raise FileNotFoundError(f"stereo folder {self.root}: no {name} directory {d}")
        self.png_scale = png_scale
        self.items: list[tuple[str, Path, Path, Path]] = []
        missing = []
        for lpath in sorted(p for p in dirs["left"].iterdir() if p.suffix.lower() in IMAGE_SUFFIXES):
            rpath = dirs["right"] / lpath.name
            dpath = find_map(dirs["disparity"], [lpath.stem], extensions=MAP_EXTENSIONS)
            if not rpath.is_file() or dpath is None:
                missing.append(lpath.name)
                continue
            self.items.append((lpath.stem, lpath, rpath, dpath))
        if missing:
            raise FileNotFoundError(
                f"stereo folder {self.root}: {len(missing)} left image(s) without a right image or a disparity "
                f"map, e.g. {missing[:5]}"
            )
        if not self.items:
            raise FileNotFoundError(f"stereo folder {self.root}: no images in {dirs['left']}")

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        """``key``; ``left``, ``right`` uint8 (H, W, 3) RGB; ``disparity`` float32 (H, W), NaN = no label."""
        key, lpath, rpath, dpath = self.items[i]
        left, right = _read_rgb(lpath), _read_rgb(rpath)
        disparity = read_map(dpath, png_scale=self.png_scale)
        if left.shape != right.shape or disparity.shape != left.shape[:2]:
            raise ValueError(f"{self.root}/{key}: left {left.shape}, right {right.shape}, disparity {disparity.shape}")
        return {"key": key, "left": left, "right": right, "disparity": disparity}

    def stream(self, *, augment: AugmentConfig = AugmentConfig(), seed: int = 0) -> "FolderStream":
        return FolderStream(self, augment=augment, seed=seed)


class FolderStream(StereoStream):
    """A :class:`StereoFolderDataset` as an infinite stream: each epoch a seeded
    permutation of the items, split by rank then by worker; positions (epoch, index)
    are seeked directly (no replay)."""

    def __init__(self, dataset: StereoFolderDataset, *, augment: AugmentConfig = AugmentConfig(), seed: int = 0):
        super().__init__()
        if seed < 0:
            raise ValueError("seed must be >= 0")
        self.dataset, self.augment, self.seed = dataset, augment, seed

    def fingerprint(self) -> str:
        names = "\n".join(str(item[1]) for item in self.dataset.items)
        return hashlib.sha256(names.encode()).hexdigest()[:16]

    def reader_samples(self, reader: Reader, start: tuple[int, ...]) -> Iterator[tuple[dict, tuple[int, ...]]]:
        epoch, index = start
        while True:
            order = np.random.default_rng(derive_seed(self.seed, _ORDER, epoch)).permutation(len(self.dataset))
            mine = order[reader.rank :: reader.world_size][reader.worker :: reader.num_workers]
            if len(mine) == 0:
                raise RuntimeError(
                    f"{self.dataset.root}: {len(self.dataset)} item(s) for {reader.world_size} rank(s) x "
                    f"{reader.num_workers} worker(s); some reader gets nothing"
                )
            for i in range(index, len(mine)):
                rng = np.random.default_rng(derive_seed(self.seed, _AUGMENT, epoch, reader.rank, reader.worker, i))
                item = self.dataset[int(mine[i])]
                valid = np.isfinite(item["disparity"]) & (item["disparity"] > 0)
                target = np.where(valid, item["disparity"], np.float32(0.0)).astype(np.float32)
                arrays = augment_pair(item["left"], item["right"], target, valid, self.augment, rng)
                yield to_tensors(item["key"], *arrays), (epoch, i + 1)
            epoch, index = epoch + 1, 0


class MixedStream(StereoStream):
    """Draws each sample from one of several streams with the given weights (e.g.
    curated pseudo-labels mixed with a synthetic set). The draw of sample ``n`` is a
    seeded function of ``n``, and the position holds every component's position,
    so a mixture resumes exactly too. Components must produce equal crop sizes."""

    def __init__(self, streams: Sequence[StereoStream], weights: Sequence[float] | None = None, *, seed: int = 0):
        super().__init__()
        if not streams:
            raise ValueError("MixedStream needs at least one stream")
        weights = [1.0] * len(streams) if weights is None else [float(w) for w in weights]
        if len(weights) != len(streams) or min(weights) < 0 or sum(weights) <= 0:
            raise ValueError(f"need one non-negative weight per stream with a positive sum, got {weights}")
        self.streams = list(streams)
        self.probabilities = np.asarray(weights) / sum(weights)
        self.seed = seed
        self.position_size = 1 + sum(s.position_size for s in self.streams)

    def fingerprint(self) -> str:
        parts = ",".join(s.fingerprint() for s in self.streams) + repr(self.probabilities.tolist())
        return hashlib.sha256(parts.encode()).hexdigest()[:16]

    def reader_samples(self, reader: Reader, start: tuple[int, ...]) -> Iterator[tuple[dict, tuple[int, ...]]]:
        n, parts, offset = start[0], [], 1
        for s in self.streams:
            parts.append(tuple(start[offset : offset + s.position_size]))
            offset += s.position_size
        iterators = [s.reader_samples(reader, p) for s, p in zip(self.streams, parts)]  # lazy generators
        while True:
            rng = np.random.default_rng(derive_seed(self.seed, _MIX, reader.rank, reader.worker, n))
            j = int(rng.choice(len(self.streams), p=self.probabilities))
            sample, parts[j] = next(iterators[j])
            n += 1
            yield sample, (n, *(v for p in parts for v in p))


def mixed(*streams: StereoStream, weights: Sequence[float] | None = None, seed: int = 0) -> MixedStream:
    """``MixedStream(streams, weights, seed=seed)``."""
    return MixedStream(streams, weights, seed=seed)


def make_loader(
    stream: StereoStream, batch_size: int, num_workers: int = 0, *, pin_memory: bool = False
) -> DataLoader:
    """A DataLoader over a stream: batching inside the workers (each batch from one
    worker, as :class:`StreamState` requires), results in dispatch order."""
    if batch_size < 1 or num_workers < 0:
        raise ValueError("batch_size must be >= 1 and num_workers >= 0")
    return DataLoader(
        stream,
        batch_size=batch_size,
        num_workers=num_workers,
        pin_memory=pin_memory,
        persistent_workers=num_workers > 0,
        in_order=True,  # the round-robin order the data position relies on
    )


def logical_workers(num_workers: int) -> int:
    """Logical readers per rank for a DataLoader with ``num_workers`` workers."""
    return max(1, num_workers)


__all__ = [
    "AugmentConfig",
    "CuratedShards",
    "DEFAULT_CROP",
    "FolderStream",
    "MixedStream",
    "Reader",
    "StereoFolderDataset",
    "StereoStream",
    "StreamState",
    "SupervisionConfig",
    "augment_pair",
    "derive_seed",
    "expand_shards",
    "logical_workers",
    "make_loader",
    "mixed",
    "supervision_target",
    "to_tensors",
]
