"""Reading a curation output where it lies: a local folder or an fsspec URL, touching only what is needed.

One reading layer for every command that reads an output (``sde stats``,
``sde validate``, ``sde inspect``, ``sde report``, ``sde refilter``), so none
needs an ``aws s3 sync`` first:

- :class:`OutputFolder` lists the folder once (:meth:`~OutputFolder.names`),
  reads small files whole (JSON), opens files for streaming
  (:meth:`~OutputFolder.open`: sequential reads in large blocks) or for
  random access (``random_access=True``: each read is one ranged request
  of exactly the bytes asked for);
- parquet sidecars are opened through the file object, so pyarrow reads
  the footer and then only the column chunks asked for
  (:meth:`~OutputFolder.read_parquet`);
- a sample of a tar is read by its members' offsets (:func:`tar_members`
  walks the 512-byte headers with ranged reads, never the data;
  :meth:`~OutputFolder.read_range` then fetches each member).

Locations go through :func:`~stereo_data_engine.storage.normalize_location`,
so a URL that went through :class:`pathlib.Path` (``s3:/bucket/run``) still
works. Credentials come from the filesystem's usual places (see
:mod:`~stereo_data_engine.storage`). Nothing read is unpickled or extracted.
"""

from __future__ import annotations

import fnmatch
import io
import os
import posixpath
import tarfile
from pathlib import Path
from typing import BinaryIO, Iterable

from .storage import filesystem, is_url, local_path, normalize_location

# Sequential reads of a remote file (a whole tar for validate, a parquet
# footer + its column chunks): large blocks, few requests.
STREAM_BLOCK = 8 << 20


def split_location(location: str | os.PathLike) -> tuple[str, str]:
    """``(folder, name)`` of a file path or URL (``s3://b/run/x.tar`` ->
    ``("s3://b/run", "x.tar")``)."""
    text = normalize_location(location).rstrip("/")
    folder, _, name = text.rpartition("/")
    if not name:
        raise ValueError(f"{location!r}: not a file path")
    return folder or ".", name


def open_file(location: str | os.PathLike, *, random_access: bool = False) -> BinaryIO:
    """A binary, seekable file object for a local path or a URL (see
    :meth:`OutputFolder.open`)."""
    folder, name = split_location(location)
    return OutputFolder(folder).open(name, random_access=random_access)


class OutputFolder:
    """The read side of a run's output folder, local or remote.

    Names are plain file names inside the folder (``shard-000001.tar``).
    Remote listings are made once and kept (:meth:`names`); an output is
    read after its run, so the folder does not change underneath."""

    def __init__(self, location: str | os.PathLike):
        self.location = normalize_location(location).rstrip("/") or "/"
        self.remote = is_url(self.location)
        self._names: list[str] | None = None
        if self.remote:
            self.fs, root = filesystem(self.location)
            self.root = root.rstrip("/")
            self.local: Path | None = None
        else:
            self.fs = None
            self.root = ""
            self.local = local_path(self.location)

    def __repr__(self) -> str:
        return f"OutputFolder({self.location!r})"

    def __str__(self) -> str:
        return self.location

    def where(self, name: str) -> str:
        """The full path or URL of ``name`` (for messages)."""
        return f"{self.location}/{name}" if self.remote else str(self.local / name)

    def _path(self, name: str) -> str:
        if "/" in name or name in ("", ".", ".."):
            raise ValueError(f"not a plain file name: {name!r}")
        return f"{self.root}/{name}"

    # ------------------------------------------------------------ listing

    def is_dir(self) -> bool:
        if not self.remote:
            return self.local.is_dir()
        return bool(self.names()) or self.fs.isdir(self.root)

    def names(self, pattern: str | None = None) -> list[str]:
        """Sorted names of the files directly in the folder, optionally
        those matching a shell ``pattern`` (``shard-*.frames.parquet``)."""
        if self._names is None:
            if not self.remote:
                self._names = sorted(p.name for p in self.local.iterdir() if p.is_file()) if self.local.is_dir() else []
            else:
                self.fs.invalidate_cache(self.root)  # a listing fsspec kept from before the run wrote
                try:
                    entries = self.fs.ls(self.root, detail=True)
                except FileNotFoundError:
                    entries = []
                self._names = sorted(posixpath.basename(e["name"].rstrip("/")) for e in entries
                                     if e.get("type") == "file")
                self._sizes = {posixpath.basename(e["name"].rstrip("/")): e.get("size") for e in entries
                               if e.get("type") == "file"}
        if pattern is None:
            return list(self._names)
        return [n for n in self._names if fnmatch.fnmatchcase(n, pattern)]

    def exists(self, name: str) -> bool:
        if not self.remote:
            return (self.local / name).is_file()
        return name in self.names()

    def size(self, name: str) -> int:
        if not self.remote:
            return (self.local / name).stat().st_size
        self.names()
        size = self._sizes.get(name)
        return int(size) if size is not None else int(self.fs.size(self._path(name)))

    # ------------------------------------------------------------ reading

    def read_bytes(self, name: str) -> bytes:
        """A whole (small) file: JSON, stats."""
        if not self.remote:
            return (self.local / name).read_bytes()
        return self.fs.cat_file(self._path(name))

    def read_text(self, name: str) -> str:
        return self.read_bytes(name).decode("utf-8")

    def open(self, name: str, *, random_access: bool = False) -> BinaryIO:
        """A binary, seekable file object. Remote, ``random_access=False``
        reads ahead in :data:`STREAM_BLOCK` blocks (streaming a tar, a
        parquet file's column chunks); ``random_access=True`` makes each
        read one ranged request of exactly that many bytes (walking tar
        headers without fetching the data between them)."""
        if not self.remote:
            return open(self.local / name, "rb")
        if random_access:
            return self.fs.open(self._path(name), "rb", cache_type="none", block_size=1 << 16)
        return self.fs.open(self._path(name), "rb", cache_type="readahead", block_size=STREAM_BLOCK)

    def read_range(self, name: str, offset: int, size: int) -> bytes:
        """``size`` bytes at ``offset`` of a file (one ranged request remote)."""
        if size <= 0:
            return b""
        if not self.remote:
            with open(self.local / name, "rb") as fh:
                fh.seek(offset)
                return fh.read(size)
        return self.fs.cat_file(self._path(name), start=offset, end=offset + size)

    def read_parquet(self, name: str, columns: Iterable[str] | None = None, **kwargs):
        """One parquet file as a pyarrow table, reading only ``columns``
        (remote: the footer, then those columns' chunks). ``kwargs`` go to
        :class:`pyarrow.parquet.ParquetFile` (``read_dictionary=...``)."""
        import pyarrow.parquet as pq

        cols = None if columns is None else list(columns)
        if not self.remote:
            return pq.ParquetFile(self.local / name, **kwargs).read(columns=cols, use_threads=False)
        metadata = self.parquet_metadata(name)
        with self.fs.open(self._path(name), "rb", cache_type="none") as fh:
            # The footer is known: pyarrow reads only the column chunks,
            # pre_buffer coalescing them into few ranged reads.
            return pq.ParquetFile(fh, metadata=metadata, pre_buffer=True, **kwargs).read(columns=cols, use_threads=False)

    def parquet_metadata(self, name: str):
        """A parquet file's footer (:class:`pyarrow.parquet.FileMetaData`)
        from two ranged reads: its length, then the footer itself (pyarrow
        on its own reads the last 64 KiB, the whole of a small sidecar)."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        if not self.remote:
            return pq.read_metadata(self.local / name)
        size = self.size(name)
        tail = self.read_range(name, max(0, size - 8), 8)
        if len(tail) != 8 or tail[4:] != b"PAR1":
            raise OSError(f"{self.where(name)}: not a parquet file (no PAR1 trailer)")
        length = int.from_bytes(tail[:4], "little")
        if not 0 < length <= size - 12:
            raise OSError(f"{self.where(name)}: parquet footer length {length} does not fit a {size}-byte file")
        footer = self.read_range(name, size - 8 - length, length)
        # A stand-in file holding only the footer: offsets inside it refer to
        # the real file and are not followed when reading the metadata.
        return pq.read_metadata(pa.BufferReader(b"PAR1" + footer + tail))

    def dataset(self, names: Iterable[str]):
        """A :mod:`pyarrow.dataset` over parquet files of the folder (filters
        and projections pushed down: only matching row groups' columns are
        read)."""
        import pyarrow.dataset as ds

        names = list(names)
        if not self.remote:
            return ds.dataset([str(self.local / n) for n in names], format="parquet")
        return ds.dataset([self._path(n) for n in names], format="parquet", filesystem=self.fs)

    def tar_members(self, name: str) -> list[tarfile.TarInfo]:
        """The member headers of a tar, in order (see :func:`tar_members`)."""
        with self.open(name, random_access=True) as fh:
            return tar_members(fh)


def tar_members(fh: BinaryIO) -> list[tarfile.TarInfo]:
    """Every member header of a tar read from a seekable file: tarfile
    reads each 512-byte header and seeks over the data, so on a
    random-access remote file only the headers are fetched. Offsets are in
    ``TarInfo.offset_data`` / ``size``."""
    with tarfile.open(fileobj=fh, mode="r:") as tf:
        return tf.getmembers()


class HashingReader(io.RawIOBase):
    """A read-only stream that hashes what passes through it: a tar is
    checked (``tarfile`` in stream mode) and its sha256 computed in one
    pass."""

    def __init__(self, fh: BinaryIO, hasher) -> None:
        super().__init__()
        self.fh, self.hasher, self.bytes_read = fh, hasher, 0

    def readable(self) -> bool:
        return True

    def readinto(self, buffer) -> int:
        data = self.fh.read(len(buffer))
        n = len(data)
        buffer[:n] = data
        self.hasher.update(data)
        self.bytes_read += n
        return n

    def drain(self) -> None:
        """Read (and hash) what is left: tar padding after the end blocks."""
        while self.read(1 << 20):
            pass
