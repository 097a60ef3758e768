"""The engine of every ``sde import``: another set's pairs converted into this project's shards, in parallel, resumable, byte-identical on a re-run.

A converted set is an :class:`ImportSource`: its family (``"fsd"``,
``"sceneflow"``, ...), its items in a fixed order, and one item made a sample
(:class:`ImportedSample`, built by :func:`imported_sample`). :func:`import_shards`
writes them as ``sde curate`` writes its output, so the training loader,
``sde validate``, ``sde stats`` read both alike:

- ``shard-XXXXXX.tar`` (shard ``i`` holds items ``i·per_shard …``; frame index =
  the item's position), ``shard-XXXXXX.frames.parquet`` (one ``kept`` row per
  sample), ``shard-XXXXXX.stats.json`` (written last: the done marker);
- ``import.json`` first: the family, its options and a fingerprint of them and
  of the items' names. A re-run with the same fingerprint skips every shard
  whose stats file exists; another fingerprint is refused (the shards would
  mix two imports);
- ``index.json`` last, from every shard's stats (what ``sde validate`` checks).

Every imported sample is ground truth (``teacher.kind: "imported"``): each
labelled pixel is ``TEACHER_VALID``, no normal check ran (``normal_check:
skipped``, so the loader supervises every labelled pixel), no sky is known.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from stereo_data_engine.config import CurateConfig
from stereo_data_engine.conventions import sanitize_name
from stereo_data_engine.output.codecs import encode_png
from stereo_data_engine.output.sample_format import (
    DISP,
    MASK,
    SCHEMA_VERSION,
    MaskFlag,
    Sample,
    code_percentiles,
    encode_disparity,
    max_encodable_disparity,
    sample_metadata,
)
from stereo_data_engine.output.writer import ShardWriter, shard_paths, write_json_atomic
from stereo_data_engine.run.index import INDEX_FILE, library_versions

IMPORT_FILE = "import.json"
NO_MODEL = {"kind": "none", "spec": "none"}


@dataclass(frozen=True)
class Camera:
    """What is known of the left view's camera: ``K`` float (3, 3) of the stored
    size, the baseline in metres (None: unknown or not metric), the field of view
    when K was derived from one, and where K came from (the schema's
    ``intrinsics_source``: ``calibration``, ``published``, ``assumed_fov``)."""

    K: np.ndarray
    baseline_m: float | None
    fov_deg: float | None
    intrinsics_source: str


@dataclass(frozen=True)
class ImportedSample:
    """One converted pair: the sample, its labelled and clipped (beyond 16 bits)
    pixel counts, and its parquet row (without ``shard_id`` and ``sample_tar``)."""

    sample: Sample
    labelled: int
    clipped: int
    row: dict


def imported_sample(*, key: str, source: str, frame_index: int, views: dict[str, bytes], disparity: np.ndarray,
                    disp_scale: float, camera: Camera, teacher: dict) -> ImportedSample:
    """A sample of ground truth: ``views`` (member name -> encoded bytes, e.g.
    ``left.png``), ``disparity`` float32 (H, W) px of the left view (NaN: no label),
    stored at ``disp_scale`` steps (within half a step where it fits in 16 bits)."""
    h, w = disparity.shape
    code = encode_disparity(disparity, disp_scale)
    labelled = np.isfinite(disparity) & (disparity > 0)
    clipped = int((labelled & (disparity > max_encodable_disparity(disp_scale))).sum())
    flags = np.where(code > 0, int(MaskFlag.TEACHER_VALID), 0).astype(np.uint8)
    valid_fraction = float((code > 0).sum() / (h * w))
    defaults = CurateConfig()
    meta = sample_metadata(**{
        "key": key, "source": source, "frame_index": frame_index, "timestamp_s": None, "width": w, "height": h,
        "K": np.asarray(camera.K, np.float64).round(6).tolist(), "baseline_m": camera.baseline_m,
        "fov_deg": camera.fov_deg, "intrinsics_source": camera.intrinsics_source,
        "disp_scale": disp_scale, "disp_shift_px": 0, "sky_disparity_px": None,
        "teacher": {"kind": "imported", **teacher}, "mono": dict(NO_MODEL), "sky": dict(NO_MODEL),
        # No normal check ran (ground truth needs none); the format still carries the
        # thresholds a later ``sde refilter`` would apply: curation's defaults.
        "normal_check": "skipped", "normal_window_px": defaults.normal_window_px, "num_checked_px": 0,
        "plane_cell_px": None, "normal_threshold_deg": float(defaults.normal_threshold_deg),
        "normal_tolerance_px": float(defaults.normal_tolerance_px),
        "normal_residual_px": float(defaults.normal_residual_px), "vertical_error_px": None,
        "valid_fraction": valid_fraction, "sky_fraction": 0.0, "consistent_fraction": None,
        "lr_consistent_fraction": None, "schema_version": SCHEMA_VERSION,
    })
    p5, p50, p95 = code_percentiles(code, (5.0, 50.0, 95.0), disp_scale) or (None, None, None)
    row = {"key": key, "source": source, "source_name": sanitize_name(source), "frame_index": frame_index,
           "status": "kept", "width": w, "height": h, "projection": "pinhole", "disp_shift_px": 0,
           "valid_fraction": valid_fraction, "sky_fraction": 0.0, "normal_check": "skipped",
           "disp_p5": p5, "disp_p50": p50, "disp_p95": p95, "disp_clipped_px": clipped}
    members = {**views, DISP: encode_png(code), MASK: encode_png(flags)}
    return ImportedSample(Sample(key, members, meta), int(labelled.sum()), clipped, row)


class ImportSource:
    """A set to import (module doc). Subclasses hold only what names the set (a
    root, a resolution, a pass), never its items: the object is sent to each worker
    process with the items of one shard. Each has a ``family`` (``"fsd"``,
    ``"sceneflow"``, ...: the first part of every sample's ``source``)."""

    family: str

    def items(self) -> Sequence[Any]:
        """Every item, in the order written (the same on every run). Raises on a
        folder that is not the set (nothing is written then)."""
        raise NotImplementedError

    def item_name(self, item: Any) -> str:
        """The item's name (part of the import's fingerprint)."""
        raise NotImplementedError

    def params(self) -> dict:
        """JSON: the options of this source that change what is written (import.json, index.json)."""
        return {}

    def convert(self, item: Any, frame_index: int, disp_scale: float) -> ImportedSample:
        raise NotImplementedError


def _write_shard(job: tuple[ImportSource, list, int, int, str, float]) -> dict:
    source, items, shard_id, first_index, out, disp_scale = job
    counts = {"samples": 0, "labelled": 0, "clipped": 0}
    with ShardWriter(Path(out), shard_id) as writer:
        for i, item in enumerate(items):
            imported = source.convert(item, first_index + i, disp_scale)
            tar = writer.add_sample(imported.sample)
            writer.add_row({**imported.row, "shard_id": shard_id, "sample_tar": tar})
            counts["samples"] += 1
            counts["labelled"] += imported.labelled
            counts["clipped"] += imported.clipped
        n = counts["samples"]
        writer.finish({"source": source.family, **counts, "frames_kept": n, "frames_rejected": 0, "frames_error": 0,
                       "rejected_by_reason": {}, "source_errors": [],
                       "backends": {"teacher": {"kind": "imported", "spec": source.family},
                                    "mono": dict(NO_MODEL), "sky": dict(NO_MODEL)}})
    return counts


def _claim_output(out: Path, record: dict) -> None:
    """Write ``import.json``, or check that the one there is this import's."""
    path = out / IMPORT_FILE
    if path.is_file():
        try:
            there = json.loads(path.read_text())
        except ValueError as exc:
            raise ValueError(f"{path}: not JSON ({exc}); remove it or use another --out") from None
        if there.get("fingerprint") != record["fingerprint"]:
            raise ValueError(f"{out}: holds another import ({there.get('family')}, {there.get('options')}, "
                             f"{there.get('items')} items); its shards would mix with these: use another --out")
        return
    if any(out.glob("shard-*")):
        raise ValueError(f"{out}: holds shards that are not an import's (no {IMPORT_FILE}): use another --out")
    write_json_atomic(path, record)


def _write_index(out: Path, record: dict, num_shards: int) -> None:
    shards = []
    for shard_id in range(num_shards):
        stats = json.loads(shard_paths(out, shard_id)["stats"].read_text())
        shards.append({"shard_id": shard_id, "tar": stats["tar"], "frames": stats["frames"],
                       "stats": shard_paths(out, shard_id)["stats"].name, "samples": stats["samples"],
                       "frames_total": stats["frames_total"], "bytes": stats["bytes"], "sha256": stats["sha256"]})
    index = {"schema_version": SCHEMA_VERSION, "fingerprint": record["fingerprint"],
             "options": {"import": record["family"], **record["options"]},
             "backends": {"teacher": {"kind": "imported", "spec": record["family"]}},
             "num_shards": len(shards), "num_samples": sum(s["samples"] for s in shards),
             "num_frames": sum(s["frames_total"] for s in shards), "shards": shards, "versions": library_versions()}
    write_json_atomic(out / INDEX_FILE, index)


def import_shards(source: ImportSource, out: str | Path, *, per_shard: int = 1000, disp_scale: float = 64.0,
                  workers: int = 1, log: Callable[[str], None] = lambda _m: None) -> dict:
    """``source`` -> shards in ``out`` (module doc), ``workers`` processes writing
    one shard each at a time. Returns counts: items (``pairs``), shards written and
    skipped, samples, labelled and clipped pixels of the shards written now."""
    if per_shard < 1 or workers < 1 or not disp_scale > 0:
        raise ValueError("per_shard and workers must be >= 1, disp_scale > 0")
    items = list(source.items())  # a wrong folder raises here, before anything is written
    names = hashlib.sha256("\n".join(source.item_name(i) for i in items).encode()).hexdigest()
    options = {**source.params(), "per_shard": per_shard, "disp_scale": float(disp_scale)}
    fingerprint = hashlib.sha256(json.dumps({"family": source.family, "options": options, "names": names},
                                            sort_keys=True).encode()).hexdigest()[:16]
    record = {"family": source.family, "options": options, "items": len(items), "fingerprint": fingerprint}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _claim_output(out, record)
    jobs, skipped = [], 0
    for shard_id, start in enumerate(range(0, len(items), per_shard)):
        if shard_paths(out, shard_id)["stats"].is_file():
            skipped += 1
            continue
        jobs.append((source, items[start:start + per_shard], shard_id, start, str(out), float(disp_scale)))
    totals = {"samples": 0, "labelled": 0, "clipped": 0}

    def done(job: tuple, counts: dict) -> None:
        log(f"shard {job[2]:06d}: {counts['samples']} pairs")
        for k in totals:
            totals[k] += counts[k]

    if workers > 1 and len(jobs) > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(min(workers, len(jobs))) as pool:
            for job, counts in zip(jobs, pool.map(_write_shard, jobs)):
                done(job, counts)
    else:
        for job in jobs:
            done(job, _write_shard(job))
    _write_index(out, record, len(range(0, len(items), per_shard)))
    return {"family": source.family, "pairs": len(items), "shards_written": len(jobs), "shards_skipped": skipped,
            "out": str(out), "disp_scale": disp_scale, **totals}
