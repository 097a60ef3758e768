"""The fixed batch lists of a search run: stored once, so every task (process or Ray) reads the same data.

Batches are dicts of tensors as :mod:`train.loader` batches them: ``left``/``right``
(B, 3, H, W) float 0–255 RGB, ``disparity`` (B, 1, H, W) px and ``valid``
(B, 1, H, W) bool (the supervised pixels). Other keys are ignored.
"""

from __future__ import annotations

import functools
import hashlib
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

BATCH_KEYS = ("left", "right", "disparity", "valid")

Batch = Mapping[str, torch.Tensor]


def take_batches(batches: Iterable[Batch], n: int) -> list[dict[str, torch.Tensor]]:
    """The first ``n`` batches of an iterable (e.g. a :func:`train.loader.make_loader`),
    keeping only :data:`BATCH_KEYS`, as CPU tensors."""
    if n < 1:
        raise ValueError(f"need at least one batch, got n={n}")
    out = []
    for batch in batches:
        missing = [k for k in BATCH_KEYS if k not in batch]
        if missing:
            raise ValueError(f"a batch lacks {missing} (has {sorted(batch)})")
        out.append({k: batch[k].detach().cpu() for k in BATCH_KEYS})
        if len(out) == n:
            return out
    raise ValueError(f"the data gave only {len(out)} of the {n} batches asked for")


def save_batches(batches: Sequence[Batch], path: str | Path) -> Path:
    """Write batches as one safetensors file (keys ``<index>.<name>``; ``valid`` as uint8)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {}
    for i, batch in enumerate(batches):
        for k in BATCH_KEYS:
            t = batch[k].detach().cpu().contiguous()
            state[f"{i:06d}.{k}"] = t.to(torch.uint8) if t.dtype == torch.bool else t.float()
    tmp = path.with_suffix(".tmp")
    save_file(state, str(tmp), metadata={"format": "stereo-data-engine/batches", "count": str(len(batches))})
    tmp.replace(path)  # atomic: a crashed write never leaves a half file behind
    return path


def load_batches(path: str | Path) -> list[dict[str, torch.Tensor]]:
    """Inverse of :func:`save_batches`."""
    state = load_file(str(path))
    count = 1 + max((int(k.split(".")[0]) for k in state), default=-1)
    batches = []
    for i in range(count):
        batch = {k: state[f"{i:06d}.{k}"] for k in BATCH_KEYS}
        batch["valid"] = batch["valid"].bool()
        batches.append(batch)
    return batches


@functools.lru_cache(maxsize=4)
def load_batches_cached(path: str, mtime_ns: int) -> list[dict[str, torch.Tensor]]:
    return load_batches(path)


def batches_fingerprint(batches: Sequence[Batch]) -> str:
    """sha256 over the batches' values (not over a file's bytes): identical data, identical id."""
    h = hashlib.sha256()
    for batch in batches:
        for k in BATCH_KEYS:
            t = batch[k].detach().cpu().contiguous()
            h.update(f"{k}{tuple(t.shape)}{t.dtype}".encode())
            h.update(t.numpy().tobytes())
    return h.hexdigest()[:16]


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:16]


def to_device(batch: Batch, device: torch.device) -> dict[str, torch.Tensor]:
    return {k: batch[k].to(device, non_blocking=True) for k in BATCH_KEYS}
