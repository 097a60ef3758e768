"""The benchmarks' scratch folders: made in the temporary directory and
removed when the script exits, so runs do not pile up clips and shards
there (a full ``bench_curate.py`` run writes about 300 MB). A script's
``--out`` / ``--work`` option keeps its folder instead."""

from __future__ import annotations

import atexit
import shutil
import tempfile
from pathlib import Path


def scratch_dir(prefix: str) -> Path:
    """A new folder ``<TMPDIR>/<prefix>XXXX``, removed at interpreter exit."""
    path = Path(tempfile.mkdtemp(prefix=prefix))
    atexit.register(shutil.rmtree, path, True)
    return path
