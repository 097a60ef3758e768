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

The input side is :func:`local_copy`: a remote video, image-pair folder or
backend folder is copied to a local temporary path for the duration of a
``with`` block, since the decoders (FFmpeg through OpenCV) and the backends
read local files.
"""

from __future__ import annotations

import errno
import hashlib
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
