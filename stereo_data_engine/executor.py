"""Running a curation: plan, resume, run shards on a local process pool,
write the index.

The shard is the unit of work and of recovery. A shard is done when its
``.stats.json`` exists; anything else left by an interrupted run (a
``.tmp`` file, a tar without stats) is removed and the shard is redone, so a
run killed at any instant and re-run ends with exactly the files of an
uninterrupted run.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import re
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

from .backends import build_backends, parse_spec, MONO_KINDS, SKY_KINDS, TEACHER_KINDS
from .config import CurateConfig
from .conventions import SCHEMA_VERSION
from .pipeline import process_shard
from .plan import WorkPlan, load_or_make_plan
from .sources import SourceSpec
from .writer import TMP_SUFFIX, shard_paths, write_json_atomic

INDEX_FILE = "index.json"
_OWN_FILES = re.compile(r"^(shard-\d{6}\.(tar|frames\.parquet|stats\.json)|plan\.json|index\.json)(\.tmp)?$")


@dataclass(frozen=True)
class RunSummary:
    out_dir: Path
    shards_total: int
    shards_run: int
    shards_skipped: int
    frames_total: int
    frames_kept: int
    source_errors: list[dict]
    resumed: bool

    @property
    def exit_code(self) -> int:
        """0 only when every source could be read."""
        return 1 if self.source_errors else 0


def validate_specs(cfg: CurateConfig) -> None:
    """Fail fast on unusable backend SPECs, before planning."""
    parse_spec(cfg.teacher, "teacher", TEACHER_KINDS)
    parse_spec(cfg.mono, "mono", MONO_KINDS)
    parse_spec(cfg.sky, "sky", SKY_KINDS)


def clear_output(out_dir: Path) -> None:
    """``--overwrite``: remove this tool's files from OUT, and nothing else."""
    for p in out_dir.iterdir():
        if p.is_file() and _OWN_FILES.match(p.name):
            p.unlink()


def _is_done(out_dir: Path, shard_id: int) -> bool:
    return shard_paths(out_dir, shard_id)["stats"].exists()


def _clean_unfinished(out_dir: Path, plan: WorkPlan) -> None:
    for p in out_dir.glob(f"*{TMP_SUFFIX}"):
        if _OWN_FILES.match(p.name):
            p.unlink()
    for unit in plan.shards:
        if not _is_done(out_dir, unit.shard_id):
            for p in shard_paths(out_dir, unit.shard_id).values():
                p.unlink(missing_ok=True)


def _set_threads(threads: int) -> None:
    import cv2

    cv2.setNumThreads(threads)
    os.environ["OMP_NUM_THREADS"] = str(threads)
    if "torch" in __import__("sys").modules:
        import torch

        torch.set_num_threads(threads)


# Worker state: built once per process by the pool initializer.
_WORKER: dict = {}


def _init_worker(cfg: CurateConfig, plan: WorkPlan, out_dir: str, threads: int) -> None:
    _set_threads(threads)
    _WORKER.update(cfg=cfg, plan=plan, out_dir=Path(out_dir),
                   backends=build_backends(cfg.teacher, cfg.mono, cfg.sky, cfg.mono_output))


def _run_shard_in_worker(index: int) -> dict:
    plan: WorkPlan = _WORKER["plan"]
    return process_shard(plan.shards[index], plan, _WORKER["backends"], _WORKER["cfg"], _WORKER["out_dir"])


def write_index(out_dir: Path, plan: WorkPlan, cfg: CurateConfig) -> dict:
    """``index.json``: every shard with sample count, bytes and sha256, plus
    the run's options and backends. No timestamps: identical runs give an
    identical index."""
    shards = []
    backends = None
    for unit in plan.shards:
        stats = json.loads(shard_paths(out_dir, unit.shard_id)["stats"].read_text(encoding="utf-8"))
        backends = backends or stats.get("backends")
        shards.append({
            "shard_id": unit.shard_id,
            "tar": stats["tar"],
            "frames": stats["frames"],
            "stats": shard_paths(out_dir, unit.shard_id)["stats"].name,
            "samples": stats["samples"],
            "frames_total": stats["frames_total"],
            "bytes": stats["bytes"],
            "sha256": stats["sha256"],
        })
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
    write_json_atomic(out_dir / INDEX_FILE, index)
    return index


def run_curation(
    sources: Iterable[SourceSpec],
    cfg: CurateConfig,
    out_dir: Path,
    *,
    threads_per_worker: int | None = None,
    on_shard_done: Callable[[dict], None] | None = None,
    on_plan: Callable[[WorkPlan, int], None] | None = None,
) -> RunSummary:
    """Curate ``sources`` into ``out_dir`` (see module doc).

    ``on_plan(plan, shards_to_run)`` and ``on_shard_done(stats)`` let the CLI
    draw progress without this module knowing about terminals."""
    validate_specs(cfg)
    out_dir.mkdir(parents=True, exist_ok=True)
    if cfg.overwrite:
        clear_output(out_dir)
    sources = list(sources)
    plan, resumed = load_or_make_plan(out_dir, sources, cfg)
    _clean_unfinished(out_dir, plan)
    (out_dir / INDEX_FILE).unlink(missing_ok=True)  # rewritten at the end; never stale

    todo = [i for i, u in enumerate(plan.shards) if not _is_done(out_dir, u.shard_id)]
    if on_plan:
        on_plan(plan, len(todo))
    threads = threads_per_worker or max(1, (os.cpu_count() or 1) // cfg.workers)
    if todo and cfg.workers == 1:
        _init_worker(cfg, plan, str(out_dir), threads)
        try:
            for i in todo:
                stats = _run_shard_in_worker(i)
                if on_shard_done:
                    on_shard_done(stats)
        finally:
            _WORKER.clear()
    elif todo:
        # spawn, not fork: workers must not inherit the parent's thread pools.
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(
            max_workers=min(cfg.workers, len(todo)), mp_context=ctx,
            initializer=_init_worker, initargs=(cfg, plan, str(out_dir), threads),
        ) as pool:
            futures = [pool.submit(_run_shard_in_worker, i) for i in todo]
            for fut in as_completed(futures):
                stats = fut.result()
                if on_shard_done:
                    on_shard_done(stats)

    index = write_index(out_dir, plan, cfg)
    source_errors: list[dict] = []
    for unit in plan.shards:
        stats = json.loads(shard_paths(out_dir, unit.shard_id)["stats"].read_text(encoding="utf-8"))
        source_errors.extend(stats.get("source_errors", []))
    return RunSummary(
        out_dir=out_dir,
        shards_total=len(plan.shards),
        shards_run=len(todo),
        shards_skipped=len(plan.shards) - len(todo),
        frames_total=index["num_frames"],
        frames_kept=index["num_samples"],
        source_errors=source_errors,
        resumed=resumed,
    )
