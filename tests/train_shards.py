"""Curated shards for the training tests, written by the curation code itself.

Members and metadata are built the way ``stereo_data_engine.label.pipeline.label_frame``
builds them (``encode_image``, ``encode_disparity``, ``encode_png``), the metadata
is validated against ``schemas/sample.schema.json``, and the tars are written
by ``ShardWriter`` (the real writer, fixed mtime).
"""

from __future__ import annotations

from pathlib import Path

import jsonschema
import numpy as np

import schemas
from stereo_data_engine.conventions import intrinsics_from_fov, sample_key
from stereo_data_engine.output.sample_format import SCHEMA_VERSION, MaskFlag, encode_disparity
from stereo_data_engine.output.writer import ShardWriter
from stereo_data_engine.output.codecs import encode_image, encode_png
from stereo_data_engine.output.sample_format import Sample

ALL_GOOD = int(MaskFlag.TEACHER_VALID | MaskFlag.NORMAL_CONSISTENT | MaskFlag.LR_CONSISTENT)


def curated_sample(
    source: str,
    frame_index: int,
    left: np.ndarray,
    right: np.ndarray,
    label: np.ndarray,
    flags: np.ndarray,
    *,
    disp_scale: float = 64.0,
    normal_check: str = "done",
    lr_checked: bool = True,
    image_format: str = "png",
    sky_disparity_px: float | None = 0.0,
) -> Sample:
    """A kept sample: label float32 (H, W), NaN = no label (sky pixels: any value,
    the sky bit wins: disp.png holds 0 there, as the pipeline writes it); flags
    uint8 (H, W); ``sky_disparity_px``: the sky label in the metadata (None:
    unknown)."""
    h, w = label.shape
    label = np.where((flags & MaskFlag.SKY) > 0, np.nan, label).astype(np.float32)
    key = sample_key(source, frame_index)
    members = {
        f"left.{image_format}": encode_image(left, image_format, 95),
        f"right.{image_format}": encode_image(right, image_format, 95),
        "disp.png": encode_png(encode_disparity(label, disp_scale)),
        "mask.png": encode_png(flags.astype(np.uint8)),
    }
    non_sky = (flags & MaskFlag.SKY) == 0
    n = max(int(non_sky.sum()), 1)
    meta = {
        "key": key,
        "source": f"/data/{source}.mp4",
        "frame_index": frame_index,
        "timestamp_s": frame_index / 10.0,
        "width": w,
        "height": h,
        "K": intrinsics_from_fov(w, h, 60.0).round(6).tolist(),
        "baseline_m": None,
        "fov_deg": 60.0,
        "intrinsics_source": "assumed_fov",
        "disp_scale": disp_scale,
        "disp_shift_px": 0 if sky_disparity_px is None else int(sky_disparity_px),
        "sky_disparity_px": sky_disparity_px,
        "teacher": {"kind": "files", "spec": "files:/teacher"},
        "mono": {"kind": "files", "spec": "files:/mono"} if normal_check == "done" else {"kind": "none", "spec": "none"},
        "sky": {"kind": "heuristic", "spec": "heuristic"},
        "normal_check": normal_check,
        "normal_threshold_deg": 30.0,
        "vertical_error_px": 0.1,
        "valid_fraction": float(((flags & MaskFlag.TEACHER_VALID) > 0)[non_sky].sum() / n),
        "sky_fraction": float((~non_sky).mean()),
        "consistent_fraction": float(((flags & MaskFlag.NORMAL_CONSISTENT) > 0)[non_sky].sum() / n)
        if normal_check == "done" else None,
        "lr_consistent_fraction": float(((flags & MaskFlag.LR_CONSISTENT) > 0)[non_sky].sum() / n)
        if lr_checked else None,
        "schema_version": SCHEMA_VERSION,
    }
    jsonschema.validate(meta, schemas.load("sample.schema.json"))
    return Sample(key, members, meta)


def write_shards(out_dir: Path, samples: list[Sample], per_shard: int) -> list[Path]:
    """``shard-000000.tar`` ... with ``per_shard`` samples each; returns the tar paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for shard_id, start in enumerate(range(0, len(samples), per_shard)):
        with ShardWriter(out_dir, shard_id) as writer:
            for sample in samples[start : start + per_shard]:
                writer.add_sample(sample)
            stats = writer.finish({})
        paths.append(out_dir / stats["tar"])
    return paths


def shifted_pair(h: int, w: int, disparity: np.ndarray | int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random texture; right row y is left row y shifted by an integer ``d(y)``:
    ``left[y, x] == right[y, x - d(y)]``. ``disparity``: an int or (H,) ints.
    Returns left, right uint8 (H, W, 3) and the label float32 (H, W), NaN where
    ``x - d(y) < 0`` (not visible in the right view)."""
    rng = np.random.default_rng(seed)
    d = np.broadcast_to(np.asarray(disparity, dtype=int), (h,))
    width = w + int(d.max())
    # Blocky texture (2x2 px): enough structure for a tiny network to match.
    tex = rng.integers(0, 256, size=(h // 2 + 1, width // 2 + 1, 3), dtype=np.uint8).repeat(2, 0).repeat(2, 1)
    tex = tex[:h, :width]
    left = np.empty((h, w, 3), np.uint8)
    right = np.empty((h, w, 3), np.uint8)
    for y in range(h):
        # Right pixel x' shows texel x' + d, left pixel x shows texel x: x_left - x_right = d.
        left[y] = tex[y, :w]
        right[y] = tex[y, d[y] : d[y] + w]
    label = np.broadcast_to(d[:, None], (h, w)).astype(np.float32).copy()
    label[np.arange(w)[None, :] < d[:, None]] = np.nan
    return left, right, label


def plane_samples(n: int, h: int, w: int, disparity, source: str = "plane", **kw) -> list[Sample]:
    """``n`` textured fronto-parallel planes at ``disparity`` px (an int, or one int per
    sample, cycled), every labelled pixel teacher-valid, normal- and LR-consistent."""
    out = []
    per_sample = list(disparity) if isinstance(disparity, (list, tuple)) else [disparity]
    for i in range(n):
        left, right, label = shifted_pair(h, w, per_sample[i % len(per_sample)], seed=100 + i)
        flags = np.where(np.isfinite(label), ALL_GOOD, 0).astype(np.uint8)
        out.append(curated_sample(source, i, left, right, label, flags, **kw))
    return out


def recipe_shards(out_dir: Path) -> Path:
    """The recipe tests' data: 4 shards x 2 samples of 48x64 planes at 2..9 px (JPEG views, as
    curated); the first 3 train (one reader per rank of a 2-rank run needs 2), the last is held out."""
    write_shards(out_dir, plane_samples(8, 48, 64, [2, 9, 4, 7, 3, 8, 5, 6], image_format="jpg"), per_shard=2)
    return out_dir
