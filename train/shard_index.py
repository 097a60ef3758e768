"""Which frames a set of shards holds: key, source and shot of every stored sample, read cheaply.

A shard ``shard-XXXXXX.tar`` (curated or imported) has its frames table
``shard-XXXXXX.frames.parquet`` beside it: three columns of it (``key``,
``source``, ``shot``, kept rows) say what the tar holds without reading one
image. Where the table is absent or holds no kept row (an output written by an
older ``sde import``), the tar's JSON members are read instead (headers are
skipped over, no image is decoded). Remote shards are read through fsspec like
every other output (:mod:`stereo_data_engine.output.storage`).

Readers: the validation split by source or shot (:mod:`train.holdout`) and the
leakage guard (:mod:`train.leakage`).
"""

from __future__ import annotations

import json
import tarfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import pyarrow.parquet as pq

from stereo_data_engine.conventions import FrameStatus
from stereo_data_engine.output.sample_format import META
from stereo_data_engine.output.storage import StorageError, open_file

_TAR = ".tar"
_FRAMES = ".frames.parquet"
_KEPT = FrameStatus.KEPT.value


@dataclass(frozen=True)
class FrameRef:
    """One stored sample: its key, its source (``video.mp4``, ``middlebury/Adirondack``...)
    and its shot within the source (None where the source was not cut into shots)."""

    key: str
    source: str
    shot: int | None


def frames_table_of(url: str) -> str | None:
    """The frames table beside a shard tar (None for a URL that is not ``*.tar``)."""
    return url[: -len(_TAR)] + _FRAMES if url.endswith(_TAR) else None


def _from_table(location: str) -> list[FrameRef] | None:
    try:
        with open_file(location, random_access=True) as fh:
            table = pq.read_table(fh, columns=["key", "source", "shot", "status"])
    except (FileNotFoundError, StorageError, OSError):
        return None
    rows = [r for r in table.to_pylist() if r["status"] == _KEPT]
    return [FrameRef(r["key"], r["source"], r["shot"]) for r in rows] or None


def _from_tar(url: str) -> list[FrameRef]:
    out = []
    with open_file(url, random_access=True) as fh, tarfile.open(fileobj=fh, mode="r:") as tar:
        for member in tar:  # headers only: member data is skipped unless extracted
            if not member.isfile() or not member.name.endswith("." + META):
                continue
            data = tar.extractfile(member)
            meta = json.loads(data.read()) if data is not None else {}
            out.append(FrameRef(str(meta.get("key", member.name[: -len(META) - 1])), str(meta.get("source", "?")),
                                None))
    return out


def shard_frames(url: str) -> list[FrameRef]:
    """The samples of one shard tar, in the tar's order where it is read (module doc)."""
    table = frames_table_of(url)
    found = _from_table(table) if table is not None else None
    return found if found is not None else _from_tar(url)


def frames_of(urls: list[str], threads: int = 16) -> dict[str, list[FrameRef]]:
    """``{url: its samples}`` for every shard, read by ``threads`` threads (object
    storage answers each small read slowly; thousands of shards are read in parallel)."""
    if len(urls) <= 1 or threads <= 1:
        return {url: shard_frames(url) for url in urls}
    with ThreadPoolExecutor(min(threads, len(urls))) as pool:
        return dict(zip(urls, pool.map(shard_frames, urls)))


class FrameIndex:
    """:func:`frames_of`, each shard read once however many times it is asked for (a run's
    split and its training record read the same shards)."""

    def __init__(self) -> None:
        self._known: dict[str, list[FrameRef]] = {}

    def of(self, urls: list[str]) -> dict[str, list[FrameRef]]:
        self._known.update(frames_of([u for u in dict.fromkeys(urls) if u not in self._known]))
        return {url: self._known[url] for url in urls}


__all__ = ["FrameIndex", "FrameRef", "frames_of", "frames_table_of", "shard_frames"]
