"""Test support: a real native crash of a curation worker on one chosen frame (never in the shipped code).

:data:`CRASH_HOOK` is a ``sitecustomize`` module put on the workers'
PYTHONPATH (:func:`write_crash_hook`): it wraps OpenCV's and numpy's readers
so that reading a file whose bytes carry a marker (:func:`mark_crash`)
crashes the process for real -- a NULL read (SIGSEGV), ``abort()``
(SIGABRT), or the process killing itself with SIGKILL as the OOM killer
would. Unmarked files read as usual, so the hook is harmless elsewhere.
"""

from __future__ import annotations

import os
from pathlib import Path

import pyarrow.parquet as pq

CRASH_HOOK = r'''
import ctypes, os, signal
import cv2
import numpy as np

_CRASHES = {b"SDE-TEST-SEGV": lambda: ctypes.string_at(0), b"SDE-TEST-ABRT": os.abort,
            b"SDE-TEST-KILL": lambda: os.kill(os.getpid(), signal.SIGKILL)}


def _check(data):
    for mark, crash in _CRASHES.items():
        if mark in data:
            crash()


def _check_path(path):
    try:
        with open(os.fsencode(os.fspath(path)), "rb") as fh:
            _check(fh.read())
    except (OSError, TypeError):
        pass


_imread, _imdecode, _load = cv2.imread, cv2.imdecode, np.load


def imread(path, *args, **kwargs):
    _check_path(path)
    return _imread(path, *args, **kwargs)


def imdecode(buf, *args, **kwargs):
    _check(np.asarray(buf).tobytes())
    return _imdecode(buf, *args, **kwargs)


def load(file, *args, **kwargs):
    if isinstance(file, (str, bytes, os.PathLike)):
        _check_path(file)
    return _load(file, *args, **kwargs)


cv2.imread, cv2.imdecode, np.load = imread, imdecode, load

# SDE_TEST_KILL_ON_REPLACE=NAME: the worker kills itself (SIGKILL) just before
# renaming a file into place as NAME -- a death at an exact point of the
# shard's write sequence, with no frame in flight and no timing race.
_replace, _kill_on = os.replace, os.environ.get("SDE_TEST_KILL_ON_REPLACE")


def replace(src, dst, *args, **kwargs):
    if _kill_on and os.path.basename(os.fspath(dst)) == _kill_on:
        os.kill(os.getpid(), signal.SIGKILL)
    return _replace(src, dst, *args, **kwargs)


os.replace = replace
'''


def write_crash_hook(folder: Path) -> Path:
    """``folder/sitecustomize.py``; put ``folder`` first on the workers' PYTHONPATH."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "sitecustomize.py").write_text(CRASH_HOOK)
    return folder


def mark_crash(path: Path, crash: str) -> None:
    """Make reading ``path`` crash a hooked worker: ``crash`` is SEGV, ABRT or KILL."""
    assert crash in ("SEGV", "ABRT", "KILL")
    with path.open("ab") as fh:  # after the PNG's IEND / the array's data: the file still decodes
        fh.write(b"SDE-TEST-" + crash.encode())


def frame_rows(out: Path) -> dict[int, dict]:
    """Every parquet row of OUT by frame index (one source)."""
    return {r["frame_index"]: r for p in sorted(out.glob("*.frames.parquet")) for r in pq.read_table(p).to_pylist()}


def worker_pids() -> list[int]:
    """This process's curation workers, found in /proc (no hook in the code under test)."""
    me, pids = os.getpid(), []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            cmdline = Path(f"/proc/{entry}/cmdline").read_bytes()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        if ppid == me and b"worker_entry" in cmdline:
            pids.append(int(entry))
    return pids
