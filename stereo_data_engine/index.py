"""``OUT/index.json``: every shard with its samples, bytes and sha256 (and its rejected tar), plus the run's options and backends."""

from __future__ import annotations

import json
from pathlib import Path

from .config import CurateConfig
from .conventions import SCHEMA_VERSION
from .plan import WorkPlan
from .storage import OutputStore
from .writer import shard_paths

INDEX_FILE = "index.json"


def _index_entry(unit_id: int, stats: dict) -> dict:
    entry = {
        "shard_id": unit_id,
        "tar": stats["tar"],
        "frames": stats["frames"],
        "stats": shard_paths(Path("."), unit_id)["stats"].name,
        "samples": stats["samples"],
        "frames_total": stats["frames_total"],
        "bytes": stats["bytes"],
        "sha256": stats["sha256"],
    }
    if "rejected_tar" in stats:  # --keep-rejected: the frames rejected after the models
        entry.update({k: stats[k] for k in ("rejected_tar", "rejected_samples", "rejected_bytes", "rejected_sha256")})
    if stats.get("failed"):
        entry["failed"] = True
    return entry


def build_index(plan: WorkPlan, cfg: CurateConfig, results: dict[int, dict]) -> dict:
    """``index.json``: every shard with sample count, bytes and sha256, plus
    the run's options and backends. No timestamps: identical runs give an
    identical index. Failed shards are listed with ``"failed": true``."""
    shards = [_index_entry(u.shard_id, results[i]) for i, u in enumerate(plan.shards)]
    backends = next((results[i]["backends"] for i in range(len(plan.shards)) if results[i].get("backends")), None)
    index = {
        "schema_version": SCHEMA_VERSION,
        "fingerprint": plan.fingerprint,
        "options": cfg.output_options(),
        "backends": backends,
        "num_shards": len(shards),
        "num_samples": sum(s["samples"] for s in shards),
        "num_frames": sum(s["frames_total"] for s in shards),
        "shards": shards,
    }
    if any("rejected_tar" in s for s in shards):
        index["num_rejected_samples"] = sum(s.get("rejected_samples", 0) for s in shards)
    failed = [s["shard_id"] for s in shards if s.get("failed")]
    if failed:
        index["failed_shards"] = failed
    return index


def write_index(out_dir: Path | str | OutputStore, plan: WorkPlan, cfg: CurateConfig,
                results: dict[int, dict] | None = None) -> dict:
    """Write ``index.json`` (reads every shard's stats when ``results`` is
    not given)."""
    store = out_dir if isinstance(out_dir, OutputStore) else OutputStore(out_dir)
    if results is None:
        names = [shard_paths(Path("."), u.shard_id)["stats"].name for u in plan.shards]
        got = store.read_many(names)
        results = {i: json.loads(got[n]) for i, n in enumerate(names)}
    index = build_index(plan, cfg, results)
    store.write_bytes(INDEX_FILE, (json.dumps(index, indent=1, sort_keys=True) + "\n").encode())
    return index
