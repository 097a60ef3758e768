"""Validation held out by source or by shot: no video (or shot) feeds both training and validation.

The default split of ``sde train recipe`` holds out the last tenth of the
shards; curated shards are cut by frame count, so one video's frames can lie on
both sides of that line and the held-out error then measures memory, not
generalisation. ``--val-split source`` holds out whole sources (videos, image
folders, an imported set's scenes), ``--val-split shot`` whole shots (a source's
cuts found at planning, ``--shots auto``; a source without shots counts as one
shot).

Which units are held out is a pure function of the unit names and the seed:
the ``ceil(fraction · n)`` units whose SHA-256 (of ``seed``, source, shot) is
smallest, at least one and never all (the ranking of the units already there
does not change as sources are added). The decision
is carried to the loaders as the set of held-out sample keys
(:class:`Holdout`), so a reader filters on ``__key__`` without decoding.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

from .shard_index import FrameIndex, FrameRef

VAL_SPLITS = ("shards", "source", "shot")


def _unit(ref: FrameRef, by: str) -> tuple[str, int | None]:
    return (ref.source, ref.shot if by == "shot" else None)


def _rank(unit: tuple[str, int | None], seed: int) -> bytes:
    return hashlib.sha256(f"{seed}\0{unit[0]}\0{unit[1]}".encode()).digest()


@dataclass(frozen=True)
class Holdout:
    """The held-out side of a split: the sample keys of the held-out units.

    ``keep(key, held_out)``: whether a stream of that side (held_out True: the
    validation stream) takes sample ``key``."""

    by: str
    keys: frozenset[str]
    units_held_out: int
    units_total: int

    def keep(self, key: str, held_out: bool) -> bool:
        return (key in self.keys) == held_out

    def digest(self) -> str:
        """A short fingerprint of the split (part of a stream's fingerprint: resume checks it)."""
        return hashlib.sha256(("\n".join(sorted(self.keys)) + self.by).encode()).hexdigest()[:16]

    def describe(self) -> dict:
        return {"by": self.by, "units_held_out": self.units_held_out, "units_total": self.units_total,
                "frames_held_out": len(self.keys)}


def plan_holdout(urls: list[str], by: str, fraction: float = 0.1, seed: int = 0,
                 index: FrameIndex | None = None) -> Holdout:
    """The split of the samples of ``urls`` by ``by`` (``source`` or ``shot``), holding out
    ``fraction`` of the units (module doc). Raises ValueError, naming ``--val-split``,
    when the shards hold a single unit (nothing can be held out)."""
    if by not in VAL_SPLITS[1:]:
        raise ValueError(f"--val-split {by!r}: expected one of {', '.join(VAL_SPLITS)}")
    if not 0 < fraction < 1:
        raise ValueError(f"--val-fraction must be in (0, 1), got {fraction}")
    frames = [ref for refs in (index or FrameIndex()).of(urls).values() for ref in refs]
    units = sorted({_unit(ref, by) for ref in frames}, key=lambda u: _rank(u, seed))
    if len(units) < 2:
        raise ValueError(f"--val-split {by}: the shards hold {len(units)} {by}(s) ({len(frames)} frames); nothing "
                         "can be held out by " + by + ": give --val-shards from other footage instead")
    held = set(units[: min(len(units) - 1, max(1, math.ceil(fraction * len(units))))])
    keys = frozenset(ref.key for ref in frames if _unit(ref, by) in held)
    return Holdout(by, keys, len(held), len(units))


__all__ = ["Holdout", "VAL_SPLITS", "plan_holdout"]
