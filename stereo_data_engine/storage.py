"""Where a run reads and writes: local paths or fsspec URLs.

Sources, ``--out`` and backend paths may be URLs (``s3://``, ``gs://``,
``memory://`` ... anything fsspec knows; ``file://`` is a local path).
Credentials and endpoints come from the usual places (``AWS_*``
environment variables, ``~/.aws``, fsspec's ``FSSPEC_<PROTOCOL>_<OPTION>``
variables), never from the command line.

The output side is :class:`OutputStore`. A local folder is written in place
(temporary name, fsync, rename). A remote folder never sees a partial file:
a shard is written whole into a local staging folder first and then
uploaded file by file -- tar, parquet, and the stats file last, so that the
stats file still marks a shard done -- each upload a single object PUT,
which object stores make visible atomically. An upload is retried a few
times in place for transient errors; if it still fails the shard attempt
fails (:class:`UploadError`) and the executor retries the shard.

The input side: planning probes a remote video through a file object with
ranged reads (:class:`RemoteStream`, see ``frames.probe_source``). A worker
streams the byte ranges of its shard's segment (``SDE_REMOTE_SOURCES=stream``,
the default, :func:`remote_source_mode`): a video through
:class:`RemoteStream`, a seekable stream of ranged reads that OpenCV's
FFmpeg backend decodes from (see ``frames.iter_frames``), an image-pair
folder one file per pair read. Where that is off or cannot work, it uses
:func:`cached_source`, a copy fetched once per machine into a bounded
cache (``SDE_CACHE_DIR``/sources, at most ``SDE_SOURCE_CACHE_GB`` GB, least
recently used first out), so the shards of one source on one machine fetch
it once; the decoder (FFmpeg through OpenCV) then reads a local file.
:func:`local_copy` (a temporary copy for one ``with`` block) remains for
``SDE_SOURCE_CACHE_GB=0``. Backend paths and calibration files are fetched
once into the cache too (:func:`localize`).
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import io
import logging
import os
import posixpath
import re
import shutil
import tempfile
import time
from contextlib import contextmanager
from functools import lru_cache
from pathlib import Path
from typing import Iterable, Iterator

log = logging.getLogger(__name__)

_SCHEME = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]+)://")
# A URL that went through pathlib.Path: "s3://b/k" became "s3:/b/k".
_COLLAPSED = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]+):/(?!/)(.*)$")

UPLOAD_ATTEMPTS = 3
UPLOAD_BACKOFF_S = 0.5

# errno values meaning "the output medium is full": the run stops (retrying
# cannot help) with a message saying so.
FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})


class StorageError(OSError):
    """A remote location cannot be used (unknown protocol, missing package,
    permission denied)."""


class UploadError(OSError):
    """An upload still failed after its in-place retries: the shard attempt
    failed and is retried by the executor."""


def is_output_full(exc: BaseException) -> bool:
    return isinstance(exc, OSError) and exc.errno in FULL_ERRNOS


@lru_cache(maxsize=1)
def _known_protocols() -> frozenset[str]:
    import fsspec

    return frozenset(fsspec.available_protocols())


def normalize_location(location: str | os.PathLike) -> str:
    """A path or URL as a string, with a URL that went through
    :class:`pathlib.Path` (``s3:/bucket/key``) repaired to ``s3://bucket/key``.

    Only fsspec protocols of two letters or more are repaired, and only when
    no local path of that name exists."""
    text = os.fspath(location)
    m = _COLLAPSED.match(text)
    if m and len(m.group(1)) > 1 and m.group(1).lower() in _known_protocols() and not os.path.exists(text):
        return f"{m.group(1)}://{m.group(2)}"
    return text


def is_url(location: str | os.PathLike) -> bool:
    """True for a non-local fsspec URL (``file://`` counts as local)."""
    m = _SCHEME.match(normalize_location(location))
    return bool(m) and m.group(1).lower() not in ("file", "local")


def local_path(location: str | os.PathLike) -> Path:
    """A local path from a path or a ``file://`` URL."""
    text = normalize_location(location)
    for prefix in ("file://", "local://"):
        if text.startswith(prefix):
            return Path(text[len(prefix):])
    return Path(text)


def filesystem(url: str):
    """(fsspec filesystem, path inside it) for a URL; a clear error when the
    protocol's package is missing."""
    import fsspec

    try:
        return fsspec.core.url_to_fs(url)
    except ImportError as exc:
        protocol = _SCHEME.match(url).group(1) if _SCHEME.match(url) else url
        hint = {"s3": "s3fs", "s3a": "s3fs", "gs": "gcsfs", "gcs": "gcsfs", "az": "adlfs", "abfs": "adlfs"}.get(protocol)
        raise StorageError(
            f"{url}: the {protocol}:// filesystem needs a package that is not installed"
            + (f" (pip install {hint})" if hint else f" ({exc})")
        ) from None
    except ValueError as exc:  # unknown protocol
        raise StorageError(f"{url}: {exc}") from None


def _retrying(what: str, fn, *args):
    """Run ``fn(*args)``, retrying transient OSErrors. Permission and
    not-found errors are permanent and raised at once as :class:`StorageError`;
    a full medium is raised as is."""
    for attempt in range(1, UPLOAD_ATTEMPTS + 1):
        try:
            return fn(*args)
        except (PermissionError, FileNotFoundError) as exc:
            raise StorageError(f"{what}: {exc}") from exc
        except OSError as exc:
            if is_output_full(exc):
                raise
            if attempt == UPLOAD_ATTEMPTS:
                raise UploadError(f"{what}: failed {UPLOAD_ATTEMPTS} times, last: {exc}") from exc
            log.warning("%s failed (%s); retrying (%d of %d)", what, exc, attempt + 1, UPLOAD_ATTEMPTS)
            time.sleep(UPLOAD_BACKOFF_S * 2 ** (attempt - 1))
    raise AssertionError("unreachable")


class OutputStore:
    """A run's output folder, local or remote (see the module doc).

    Names are plain file names inside the folder (``shard-000001.tar``);
    the store never creates sub-folders."""

    def __init__(self, location: str | os.PathLike):
        self.location = normalize_location(location)
        self.remote = is_url(self.location)
        if self.remote:
            self.fs, self._root = filesystem(self.location)
            self._root = self._root.rstrip("/")
            self.local: Path | None = None
        else:
            self.fs = None
            self.local = local_path(self.location)

    def __repr__(self) -> str:
        return f"OutputStore({self.location!r})"

    def __reduce__(self):  # workers rebuild their own filesystem object
        return (OutputStore, (self.location,))

    def where(self, name: str) -> str:
        """The full path or URL of ``name``, for messages."""
        if self.remote:
            return self.location.rstrip("/") + "/" + name
        return str(self.local / name)

    def _path(self, name: str) -> str:
        if "/" in name or name in ("", ".", ".."):
            raise ValueError(f"not a plain file name: {name!r}")
        return f"{self._root}/{name}"

    def makedirs(self) -> None:
        if self.remote:
            self.fs.makedirs(self._root, exist_ok=True)
        else:
            self.local.mkdir(parents=True, exist_ok=True)

    def list_names(self) -> set[str]:
        """Names of the files directly in the folder (one listing)."""
        if not self.remote:
            return {p.name for p in self.local.iterdir() if p.is_file()} if self.local.is_dir() else set()
        self.fs.invalidate_cache(self._root)
        try:
            entries = self.fs.ls(self._root, detail=True)
        except FileNotFoundError:
            return set()
        return {posixpath.basename(e["name"].rstrip("/")) for e in entries if e.get("type") == "file"}

    def exists(self, name: str) -> bool:
        if not self.remote:
            return (self.local / name).exists()
        return self.fs.exists(self._path(name))

    def read_bytes(self, name: str) -> bytes:
        if not self.remote:
            return (self.local / name).read_bytes()
        return self.fs.cat_file(self._path(name))

    def read_many(self, names: Iterable[str]) -> dict[str, bytes]:
        """Several small files at once (concurrent requests on object stores)."""
        names = list(names)
        if not self.remote:
            return {n: (self.local / n).read_bytes() for n in names}
        if not names:
            return {}
        got = self.fs.cat([self._path(n) for n in names], on_error="raise")
        by_path = {posixpath.basename(k): v for k, v in got.items()}
        return {n: by_path[n] for n in names}

    def write_bytes(self, name: str, data: bytes) -> None:
        """Write a whole file atomically (local: temp + fsync + rename;
        remote: one PUT)."""
        if self.remote:
            _retrying(f"upload {self.where(name)}", self.fs.pipe_file, self._path(name), data)
            return
        from .writer import TMP_SUFFIX

        final = self.local / name
        tmp = final.with_name(final.name + TMP_SUFFIX)
        try:
            with open(tmp, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, final)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise

    def remove(self, names: Iterable[str]) -> None:
        """Remove files that exist among ``names`` (missing ones are fine)."""
        names = list(names)
        if not self.remote:
            for n in names:
                (self.local / n).unlink(missing_ok=True)
            return
        present = self.list_names() & set(names)
        if present:
            self.fs.rm([self._path(n) for n in sorted(present)])

    def upload(self, local_file: Path, name: str) -> None:
        _retrying(f"upload {self.where(name)}", self.fs.put_file, str(local_file), self._path(name))

    def publish(self, staging: Path, names: list[str]) -> None:
        """Upload staged files in the given order (the done marker last)."""
        for name in names:
            self.upload(staging / name, name)


STAGING_PREFIX = "sde-staging-"
_STAGING_LOCK = ".lock"


class StagingRoot:
    """A local folder (in the temporary directory) where shards bound for a
    remote output are written whole before their upload, held under an
    exclusive ``flock`` on its ``.lock`` file while the process that made it
    lives. The kernel drops the lock when that process dies however it dies,
    so a folder whose lock is free is a dead run's leftover: creating a new
    root first removes those (a run killed with SIGKILL, by the OOM killer or
    with its machine leaves its staged shards behind, hundreds of MB each).
    :meth:`close` removes the folder; its lock file descriptor is not
    inherited by subprocesses (``O_CLOEXEC``)."""

    def __init__(self) -> None:
        remove_dead_staging()
        self.path = Path(tempfile.mkdtemp(prefix=STAGING_PREFIX))
        # Locked under a temporary name and renamed: a concurrent clean-up
        # never sees a .lock that is not held yet.
        self._fd = os.open(self.path / ".lock.new", os.O_CREAT | os.O_RDWR | os.O_CLOEXEC, 0o600)
        fcntl.flock(self._fd, fcntl.LOCK_EX)
        os.rename(self.path / ".lock.new", self.path / _STAGING_LOCK)

    def close(self) -> None:
        if self._fd is None:
            return
        shutil.rmtree(self.path, ignore_errors=True)
        os.close(self._fd)
        self._fd = None


def remove_dead_staging(tmp: Path | None = None) -> list[Path]:
    """Remove the staging folders in ``tmp`` (default: the temporary
    directory) whose lock no process holds; returns those removed. A folder
    without a lock file (one being created, or another tool's) is left."""
    removed = []
    for folder in sorted(Path(tmp or tempfile.gettempdir()).glob(STAGING_PREFIX + "*")):
        try:
            fd = os.open(folder / _STAGING_LOCK, os.O_RDWR | os.O_CLOEXEC)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:  # held: its run is alive
            continue
        finally:
            os.close(fd)  # closing drops the lock taken just now
        shutil.rmtree(folder, ignore_errors=True)
        removed.append(folder)
        log.info("removed %s, left by a run that died", folder)
    return removed


@contextmanager
def local_copy(location: str) -> Iterator[Path]:
    """A local path for ``location``: the path itself when local, else a
    temporary copy (a file, or a folder copied recursively) removed at the
    end of the block."""
    if not is_url(location):
        yield local_path(location)
        return
    fs, path = filesystem(normalize_location(location))
    tmp = Path(tempfile.mkdtemp(prefix="sde-src-"))
    try:
        name = posixpath.basename(path.rstrip("/")) or "source"
        dest = tmp / name
        if fs.isdir(path):
            fs.get(path.rstrip("/") + "/", str(dest), recursive=True)
        else:
            fs.get_file(path, str(dest))
        yield dest
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def cache_dir_for(url: str, root: Path | None = None) -> Path:
    """A deterministic local cache folder for a remote backend path."""
    base = root or Path(os.environ.get("SDE_CACHE_DIR") or Path.home() / ".cache" / "sde")
    return base / "remote" / hashlib.sha256(url.encode()).hexdigest()[:16]


def localize(url: str, root: Path | None = None) -> Path:
    """Copy a remote file or folder (a backend's model or maps) into the
    local cache once and return the local path. A finished copy is marked
    by a ``.complete`` file, so an interrupted copy is redone."""
    url = normalize_location(url)
    cache = cache_dir_for(url, root)
    fs, path = filesystem(url)
    name = posixpath.basename(path.rstrip("/")) or "data"
    dest = cache / name
    marker = cache / ".complete"
    if marker.exists():
        return dest
    if cache.exists():
        shutil.rmtree(cache)
    cache.mkdir(parents=True)
    if fs.isdir(path):
        fs.get(path.rstrip("/") + "/", str(dest), recursive=True)
    else:
        fs.get_file(path, str(dest))
    marker.write_text(url + "\n")
    return dest


# ---------------------------------------------------------------- source cache

DEFAULT_SOURCE_CACHE_GB = 50.0
REMOTE_READ_BLOCK = 1 << 16  # the smallest ranged read (a probe's header reads, a seek): 64 KiB (FFmpeg reads 32 KiB at a time)


def cache_root() -> Path:
    return Path(os.environ.get("SDE_CACHE_DIR") or Path.home() / ".cache" / "sde")


def source_cache_limit() -> int:
    """Bytes the per-machine source cache may hold (``SDE_SOURCE_CACHE_GB``,
    default 50; 0 turns the cache off: every use fetches a temporary copy)."""
    text = os.environ.get("SDE_SOURCE_CACHE_GB")
    if text is None or not text.strip():
        return int(DEFAULT_SOURCE_CACHE_GB * 1e9)
    try:
        value = float(text)
    except ValueError:
        raise StorageError(f"SDE_SOURCE_CACHE_GB={text!r}: not a number of GB") from None
    if not value >= 0:
        raise StorageError(f"SDE_SOURCE_CACHE_GB={text!r}: must be >= 0")
    return int(value * 1e9)


REMOTE_SOURCE_MODES = ("stream", "cache")


def remote_source_mode() -> str:
    """How a worker reads a remote source (``SDE_REMOTE_SOURCES``):
    ``stream`` (default) reads only the byte ranges of its segment,
    ``cache`` fetches the whole source into the per-machine cache first."""
    text = (os.environ.get("SDE_REMOTE_SOURCES") or "").strip()
    if not text:
        return "stream"
    if text.lower() not in REMOTE_SOURCE_MODES:
        raise StorageError(f"SDE_REMOTE_SOURCES={text!r}: must be one of {', '.join(REMOTE_SOURCE_MODES)}")
    return text.lower()


# Ranged reads of a streamed source. A read where no run of reads ended
# asks for STREAM_BLOCK_MIN bytes; a read that continues a run asks for an
# eighth of what the run has fetched so far (STREAM_RUN_SHARE; at most
# STREAM_BLOCK_MAX). So header reads and seeks cost a small block, a long
# sequential decode takes ~40 requests for its first 64 MiB and one per
# 8 MiB after that, and what is fetched past the last byte the decoder
# wanted is at most an eighth of the run plus one small block.
STREAM_BLOCK_MIN = REMOTE_READ_BLOCK
STREAM_BLOCK_MAX = 8 << 20
STREAM_RUN_SHARE = 8
STREAM_KEEP_BYTES = 32 << 20  # fetched ranges kept per stream (the header's, the read position's)


class RemoteStream(io.BufferedIOBase):
    """A remote file as a seekable, read-only binary stream of ranged reads
    (sizes: see the constants above; ranges kept up to
    :data:`STREAM_KEEP_BYTES`, least recently used out), for a decoder that
    calls back into Python: OpenCV's ``VideoCapture`` on a stream, PyAV's
    probe.

    Its ``read`` and ``seek`` never raise -- a Python exception inside a
    native decoder's callback crashes the process -- so a failure (the
    object deleted, the network down after fsspec's retries, a server that
    answers a ranged read with other bytes) ends the stream like an end of
    file, and the exception is kept in :attr:`error` for the caller to
    report once the decoder returns. Opening (a missing object) raises as
    usual, before any decoder sees the stream. :attr:`fetched` and
    :attr:`requests` count what was read from the store."""

    def __init__(self, url: str, min_block: int = STREAM_BLOCK_MIN, max_block: int = STREAM_BLOCK_MAX):
        super().__init__()
        self.url = normalize_location(url)
        self._fs, self._path = filesystem(self.url)
        self.size = int(self._fs.info(self._path)["size"])
        self._min, self._max = min_block, max(min_block, max_block)
        self._ranges: dict[int, bytes] = {}  # start -> bytes; insertion order = least recently used first
        self._kept = 0
        self._pos = 0
        self._run_end: int | None = None
        self._run_bytes = 0
        self.error: BaseException | None = None
        self.fetched = 0
        self.requests = 0

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def tell(self) -> int:
        return self._pos

    def _fetch(self, pos: int) -> bytes:
        if pos != self._run_end:
            self._run_bytes = 0
        length = max(self._min, min(self._max, self._run_bytes // STREAM_RUN_SHARE))
        following = min((s for s in self._ranges if s > pos), default=self.size)
        end = min(pos + length, following, self.size)
        data = self._fs.cat_file(self._path, start=pos, end=end)
        self.requests += 1
        if len(data) != end - pos:
            raise StorageError(f"{self.url}: a ranged read of bytes {pos}-{end - 1} returned {len(data)} bytes "
                               "(a server without range requests?)")
        self.fetched += len(data)
        self._run_end, self._run_bytes = end, self._run_bytes + len(data)
        self._ranges[pos] = data
        self._kept += len(data)
        while self._kept > STREAM_KEEP_BYTES and len(self._ranges) > 1:
            oldest = next(iter(self._ranges))
            self._kept -= len(self._ranges.pop(oldest))
        return data

    def _range_at(self, pos: int) -> tuple[int, bytes]:
        for start, data in self._ranges.items():
            if start <= pos < start + len(data):
                self._ranges[start] = self._ranges.pop(start)  # most recently used now
                return start, data
        return pos, self._fetch(pos)

    def read(self, n: int | None = -1) -> bytes:
        if self.error is not None:
            return b""
        try:
            want = self.size - self._pos if n is None or n < 0 else min(n, self.size - self._pos)
            pieces = []
            while want > 0:
                start, data = self._range_at(self._pos)
                piece = data[self._pos - start: self._pos - start + want]
                pieces.append(piece)
                self._pos += len(piece)
                want -= len(piece)
            return b"".join(pieces)
        except Exception as exc:  # noqa: BLE001 - see the class doc: never raise into the decoder
            self.error = exc
            return b""

    def read1(self, n: int = -1) -> bytes:
        return self.read(n)

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self._pos, io.SEEK_END: self.size}.get(whence)
        if self.error is not None or base is None or base + offset < 0:
            return -1
        self._pos = base + offset
        return self._pos

    def close(self) -> None:
        self._ranges.clear()
        super().close()


def _object_version(fs, path: str) -> str:
    """What identifies the content at ``path``: size plus ETag / mtime
    (a file or every file of a folder), so a rewritten object is fetched
    again rather than served stale."""
    if fs.isdir(path):
        entries = fs.find(path.rstrip("/"), detail=True)
        items = sorted((k, v.get("size"), v.get("ETag") or v.get("mtime") or v.get("LastModified")) for k, v in entries.items())
    else:
        info = fs.info(path)
        items = [(path, info.get("size"), info.get("ETag") or info.get("mtime") or info.get("LastModified"))]
    return hashlib.sha256(repr(items).encode()).hexdigest()[:16]


def _dir_bytes(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def _evict(root: Path, keep: Path, limit: int) -> None:
    """Remove least recently used finished entries until the cache fits
    ``limit``; entries in use (shared lock held) or being fetched stay."""
    import fcntl

    entries = []
    for entry in root.iterdir():
        marker = entry / ".complete"
        if entry == keep or not marker.exists():
            continue
        entries.append((marker.stat().st_mtime, entry))
    total = sum(_dir_bytes(e / "data") for _, e in entries if (e / "data").exists()) + _dir_bytes(keep / "data")
    for _, entry in sorted(entries):
        if total <= limit:
            return
        lock = entry / ".lock"
        try:
            fh = open(lock, "a+")
        except OSError:
            continue
        with fh:
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                continue  # in use by a worker
            size = _dir_bytes(entry / "data") if (entry / "data").exists() else 0
            (entry / ".complete").unlink(missing_ok=True)
            shutil.rmtree(entry / "data", ignore_errors=True)
            total -= size


@contextmanager
def cached_source(location: str, fetch: bool = True) -> Iterator[Path | None]:
    """A local path for a remote source (a file or a folder), from the
    per-machine source cache, fetched on first use; the entry is locked
    (shared) for the ``with`` block so eviction leaves it alone. Local
    locations are yielded as they are; with the cache off (limit 0) a
    temporary copy is used (:func:`local_copy`). ``fetch=False``: only a
    copy the cache already holds (``None`` when it holds none; nothing is
    fetched)."""
    import fcntl

    if not is_url(location):
        yield local_path(location)
        return
    limit = source_cache_limit()
    if limit == 0:
        if not fetch:
            yield None
            return
        with local_copy(location) as path:
            yield path
        return
    url = normalize_location(location)
    fs, path = filesystem(url)
    version = _object_version(fs, path)
    root = cache_root() / "sources"
    entry = root / hashlib.sha256(f"{url}\n{version}".encode()).hexdigest()[:24]
    if not fetch and not (entry / ".complete").exists():
        yield None
        return
    entry.mkdir(parents=True, exist_ok=True)
    name = posixpath.basename(path.rstrip("/")) or "source"
    data = entry / "data" / name
    with open(entry / ".lock", "a+") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # one fetch per machine; others wait for it
        present = False
        try:
            present = (entry / ".complete").exists()  # (without fetch: may have been evicted meanwhile)
            if not present and fetch:
                shutil.rmtree(entry / "data", ignore_errors=True)
                (entry / "data").mkdir()
                if fs.isdir(path):
                    fs.get(path.rstrip("/") + "/", str(data), recursive=True)
                else:
                    fs.get_file(path, str(data))
                (entry / ".complete").write_text(url + "\n")
                _evict(root, entry, limit)
                present = True
            if present:
                os.utime(entry / ".complete")  # least recently used goes first
        finally:
            fcntl.flock(lock, fcntl.LOCK_SH)  # downgrade: readers share the entry
        try:
            yield data if present else None
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def local_file(location: str | os.PathLike) -> Path:
    """A local path for a small file that may be a URL (a calibration
    file): a remote one is fetched once per content version into the
    cache (``SDE_CACHE_DIR``/files) and that copy's path returned; its
    file name is kept, since readers go by the extension. A missing remote
    file raises :class:`FileNotFoundError`."""
    if not is_url(location):
        return local_path(location)
    url = normalize_location(location)
    fs, path = filesystem(url)
    version = _object_version(fs, path)  # FileNotFoundError when missing
    dest = cache_root() / "files" / hashlib.sha256(f"{url}\n{version}".encode()).hexdigest()[:24] / posixpath.basename(path)
    if not dest.is_file():
        dest.parent.mkdir(parents=True, exist_ok=True)
        tmp = dest.with_name(f".{dest.name}.{os.getpid()}.part")
        try:
            fs.get_file(path, str(tmp))
            os.replace(tmp, dest)
        finally:
            tmp.unlink(missing_ok=True)
    return dest
