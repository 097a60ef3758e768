"""Versioned schemas of everything ``sde curate`` writes.

- ``sample.schema.json``: the ``json`` member of every sample (JSON Schema).
- ``shard_stats.schema.json``: ``shard-XXXXXX.stats.json`` (JSON Schema).
- ``index.schema.json``: ``index.json`` (JSON Schema).
- ``frames.columns.json``: the columns of ``shard-XXXXXX.frames.parquet``,
  with their Arrow types and meaning; the writer builds its Arrow schema from
  this file, so the file is the single source of truth.
"""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources

SCHEMA_FILES = ("sample.schema.json", "shard_stats.schema.json", "index.schema.json", "frames.columns.json")


@lru_cache(maxsize=None)
def load(name: str) -> dict:
    """Load one schema file by name (e.g. ``"sample.schema.json"``)."""
    if name not in SCHEMA_FILES:
        raise KeyError(f"unknown schema {name!r} (known: {', '.join(SCHEMA_FILES)})")
    return json.loads(resources.files(__name__).joinpath(name).read_text(encoding="utf-8"))
