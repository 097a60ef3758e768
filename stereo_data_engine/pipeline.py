"""The per-frame labelling pipeline and the per-shard unit of work.

:func:`label_frame` takes one decoded pair through the gates, the
rectification check, the three backends, normals and masks, and returns a
:class:`FrameResult`: always a parquet row, plus the encoded sample when the
frame is kept. A rejected frame carries one reason; a broken frame (a backend
failure, a bad map) is an ``error`` row. Bugs are not caught here.

:func:`process_shard` streams the segments of one shard through it and
writes the shard's files.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import normals as nrm
from .align import apply_scale_shift, fit_scale_shift
from .backends import Backends, BackendError, FrameRef
from .config import CurateConfig
from .conventions import SCHEMA_VERSION, FrameStatus, encode_disparity, intrinsics_from_fov, sample_key
from .frames import FrameReadError, SourceReadError, StereoFrame, frame_change, iter_frames, sharpness_score, thumbnail
from .masks import KeepThresholds, reason_token, compute_masks, decide_keep, encode_mask_flags, frame_fractions, label_disparity
from .plan import ShardUnit, WorkPlan
from .rectify import (
    CalibrationError,
    RectificationReject,
    Rectifier,
    check_rectification,
    disparity_search_range,
    load_calibration,
    shift_right_image,
)
from .sources import SourceSpec
from .writer import Sample, ShardWriter, encode_image, encode_png


@dataclass
class SourceContext:
    """Per-source state inside one shard: geometry and the duplicate gate."""

    spec: SourceSpec
    rectifier: Rectifier | None
    fov_deg: float
    previous_thumb: np.ndarray | None = None
    # Sharpness of recent sampled frames: blur is judged against the source's
    # own typical sharpness, since absolute Laplacian variance depends on content.
    recent_sharpness: deque = field(default_factory=lambda: deque(maxlen=15))


@dataclass
class FrameResult:
    row: dict
    sample: Sample | None = None


def _row(spec: SourceSpec, key: str, frame_index: int, ts: float | None, shard_id: int) -> dict:
    return {"key": key, "source": spec.path, "source_name": spec.name, "shard_id": shard_id,
            "frame_index": frame_index, "timestamp_s": ts}


def _finish(row: dict, status: FrameStatus, reason: str | None) -> dict:
    row["status"] = status.value
    row["reason"] = reason
    row["reason_code"] = None if reason is None else reason_token(reason)
    return row


def _nan_to_none(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def label_frame(
    frame: StereoFrame, ctx: SourceContext, backends: Backends, cfg: CurateConfig, shard_id: int
) -> FrameResult:
    """Run one decoded pair through the whole pipeline (see module doc)."""
    spec = ctx.spec
    key = sample_key(spec.name, frame.frame_index)
    row = _row(spec, key, frame.frame_index, frame.timestamp_s, shard_id)
    ref = FrameRef(key=key, stem=frame.stem)
    t = {}

    def reject(reason: str) -> FrameResult:
        row.update({f"{k}_ms": v for k, v in t.items()})
        return FrameResult(_finish(row, FrameStatus.REJECTED, reason))

    def error(reason: str) -> FrameResult:
        row.update({f"{k}_ms": v for k, v in t.items()})
        return FrameResult(_finish(row, FrameStatus.ERROR, reason))

    left, right = frame.left, frame.right
    h, w = left.shape[:2]
    row.update(width=w, height=h)

    # --- gates: cheap, before any model
    t0 = time.perf_counter()
    sharp = sharpness_score(left)
    thumb = thumbnail(left)
    change = frame_change(ctx.previous_thumb, thumb)
    ctx.previous_thumb = thumb
    row.update(sharpness=sharp, frame_change=change)
    typical = float(np.median(ctx.recent_sharpness)) if len(ctx.recent_sharpness) >= 3 else None
    ctx.recent_sharpness.append(sharp)
    if sharp < cfg.min_sharpness:
        return reject(f"blurred: sharpness {sharp:.1f} < {cfg.min_sharpness:g}")
    if typical is not None and sharp < cfg.min_relative_sharpness * typical:
        return reject(f"blurred: sharpness {sharp:.1f} < {cfg.min_relative_sharpness:g} x recent median {typical:.1f}")
    if change is not None and change < cfg.min_frame_change:
        return reject(f"duplicate: change {change:.2f} < {cfg.min_frame_change:g}")

    # --- rectification (with calibration) and its check (always)
    if ctx.rectifier is not None:
        try:
            left, right = ctx.rectifier.rectify(left, right)
        except ValueError as exc:  # frame size differs from the calibration's
            return error(f"calibration_mismatch: {exc}")
        K = ctx.rectifier.K
        baseline_m = ctx.rectifier.baseline_m
    else:
        K = intrinsics_from_fov(w, h, ctx.fov_deg)
        baseline_m = None
    check = check_rectification(left, right, min_matches=cfg.min_matches)
    row.update(num_matches=check.num_matches, vertical_error_px=_nan_to_none(check.vertical_error_px),
               match_disp_min_px=_nan_to_none(check.disp_min_px), match_disp_max_px=_nan_to_none(check.disp_max_px))
    t["rectify"] = (time.perf_counter() - t0) * 1000.0
    rectification_problem = check.reject_reason(max_vertical_error_px=cfg.max_vertical_error)
    if rectification_problem is not None:
        return reject(rectification_problem)
    try:
        search = disparity_search_range(check, max_disparity=cfg.max_disparity, negative=cfg.negative_disparity)
    except RectificationReject as exc:
        return reject(exc.reason)
    row.update(disp_shift_px=search.shift_px, search_min_disparity=search.min_disparity,
               search_num_disparities=search.num_disparities)
    if search.shift_px:
        right = shift_right_image(right, search.shift_px)

    # --- teacher
    t0 = time.perf_counter()
    try:
        teacher = backends.teacher(left, right, min_disparity=search.min_disparity,
                                   num_disparities=search.num_disparities, ref=ref)
    except BackendError as exc:
        return error(f"teacher_failed: {exc}")
    t["teacher"] = (time.perf_counter() - t0) * 1000.0
    disparity = np.where(np.isfinite(teacher.disparity) & (teacher.disparity > 0), teacher.disparity, np.nan).astype(np.float32)
    if not np.isfinite(disparity).any():
        return error("teacher_no_output: the teacher returned no finite positive disparity")

    # --- sky (classical detectors use the teacher disparity)
    t0 = time.perf_counter()
    try:
        # Classical detectors look for ~0 disparity: give them the disparity of the unshifted pair.
        sky = backends.sky(left, disparity - search.shift_px, ref=ref)
    except BackendError as exc:
        return error(f"sky_failed: {exc}")
    t["sky"] = (time.perf_counter() - t0) * 1000.0

    # --- monocular depth, aligned when relative
    angle = mono_known = None
    if backends.mono is not None:
        t0 = time.perf_counter()
        try:
            mono = backends.mono(left, ref=ref)
        except BackendError as exc:
            return error(f"mono_failed: {exc}")
        t["mono"] = (time.perf_counter() - t0) * 1000.0
        values = np.where(np.isfinite(mono.values) & (mono.values > 0), mono.values, np.nan).astype(np.float32)
        if not np.isfinite(values).any():
            return error("mono_no_output: the monocular model returned no finite positive value")
        t0 = time.perf_counter()
        if mono.kind == "inverse":
            try:
                fit = fit_scale_shift(values, disparity, valid=np.isfinite(disparity) & ~sky)
            except ValueError as exc:
                return reject(f"mono_fit_failed: {exc}")
            row.update(mono_fit_scale=fit.scale, mono_fit_shift=fit.shift, mono_fit_residual_px=fit.residual_px)
            mono_normals = nrm.normals_from_disparity(apply_scale_shift(values, fit), K, cfg.normal_smoothing)
        else:
            mono_normals = nrm.normals_from_depth(values, K, cfg.normal_smoothing)
        teacher_normals = nrm.normals_from_disparity(disparity, K, cfg.normal_smoothing)
        angle = nrm.normal_angle_deg(teacher_normals, mono_normals)
        mono_known = np.isfinite(mono_normals[..., 0])
        t["normals"] = (time.perf_counter() - t0) * 1000.0

    masks = compute_masks(disparity, teacher.lr_consistent, sky, angle, threshold_deg=cfg.normal_threshold_deg,
                          mono_known=mono_known)
    fr = frame_fractions(masks)
    label = label_disparity(disparity, masks)
    labelled = label[np.isfinite(label) & (label > 0)]
    p5, p50, p95 = (np.percentile(labelled, [5, 50, 95]).tolist() if labelled.size else (None, None, None))
    row.update(
        valid_fraction=fr.valid_fraction, lr_consistent_fraction=fr.lr_consistent_fraction,
        sky_fraction=fr.sky_fraction, consistent_fraction=fr.consistent_fraction,
        normal_check="skipped" if masks.normal_check_skipped else "done",
        disp_p5=p5, disp_p50=p50, disp_p95=p95,
    )
    reason = decide_keep(fr, KeepThresholds(min_consistent=cfg.min_consistent, min_valid=cfg.min_valid, max_sky=cfg.max_sky))
    if reason is not None:
        return reject(reason)

    # --- encode the sample
    t0 = time.perf_counter()
    disp_code = encode_disparity(label, cfg.disp_scale)
    clipped = int(np.count_nonzero((label * cfg.disp_scale > 65535) & np.isfinite(label)))
    flags = encode_mask_flags(masks, lr_checked=teacher.lr_consistent is not None)
    ext = cfg.image_format
    members = {
        f"left.{ext}": encode_image(left, ext, cfg.jpeg_quality),
        f"right.{ext}": encode_image(right, ext, cfg.jpeg_quality),
        "disp.png": encode_png(disp_code),
        "mask.png": encode_png(flags),
    }
    t["encode"] = (time.perf_counter() - t0) * 1000.0
    row["disp_clipped_px"] = clipped
    meta = {
        "key": key,
        "source": spec.path,
        "frame_index": frame.frame_index,
        "timestamp_s": frame.timestamp_s,
        "width": w,
        "height": h,
        "K": np.asarray(K, dtype=float).round(6).tolist(),
        "baseline_m": baseline_m,
        "fov_deg": None if ctx.rectifier is not None else ctx.fov_deg,
        "intrinsics_source": "calibration" if ctx.rectifier is not None else "assumed_fov",
        "disp_scale": cfg.disp_scale,
        "disp_shift_px": search.shift_px,
        "teacher": backends.teacher.identity.to_json(),
        "mono": backends.mono.identity.to_json() if backends.mono is not None else {"kind": "none", "spec": "none"},
        "sky": backends.sky.identity.to_json(),
        "normal_check": "skipped" if masks.normal_check_skipped else "done",
        "normal_threshold_deg": cfg.normal_threshold_deg,
        "vertical_error_px": _nan_to_none(check.vertical_error_px),
        "valid_fraction": fr.valid_fraction,
        "sky_fraction": fr.sky_fraction,
        "consistent_fraction": fr.consistent_fraction,
        "lr_consistent_fraction": fr.lr_consistent_fraction,
        "schema_version": SCHEMA_VERSION,
    }
    row.update({f"{k}_ms": v for k, v in t.items()})
    return FrameResult(_finish(row, FrameStatus.KEPT, None), Sample(key, members, meta))


def _source_context(spec: SourceSpec, cfg: CurateConfig) -> SourceContext:
    rectifier = None
    if spec.calib is not None:
        rectifier = Rectifier.from_calibration(load_calibration(spec.calib))
    return SourceContext(spec, rectifier, spec.fov_deg if spec.fov_deg is not None else cfg.fov_deg)


def process_shard(unit: ShardUnit, plan: WorkPlan, backends: Backends, cfg: CurateConfig, out_dir: Path) -> dict:
    """Label every frame of one shard and write its files; returns its stats.

    Source-level failures (unreadable file, bad calibration) become one
    ``error`` row (frame_index -1) and the shard goes on with its other
    segments."""
    started = time.perf_counter()
    source_errors: list[dict] = []
    with ShardWriter(out_dir, unit.shard_id) as writer:
        for seg in unit.segments:
            spec = plan.sources[seg.source_index]

            def source_error(reason: str) -> None:
                row = _finish(_row(spec, f"{spec.name}_source", -1, None, unit.shard_id), FrameStatus.ERROR, reason)
                writer.add_row(row)
                source_errors.append({"source": spec.path, "reason": reason})

            if seg.error is not None:
                source_error(seg.error)
                continue
            try:
                ctx = _source_context(spec, cfg)
            except CalibrationError as exc:
                source_error(f"calibration_invalid: {exc}")
                continue
            try:
                t_dec = time.perf_counter()
                for item in iter_frames(spec, seg.frame_range(), expected_end=seg.expected_end):
                    decode_ms = (time.perf_counter() - t_dec) * 1000.0
                    if isinstance(item, FrameReadError):
                        idx = item.frame_index
                        row = _row(spec, sample_key(spec.name, idx), idx, item.timestamp_s, unit.shard_id)
                        writer.add_row(_finish(row, FrameStatus.ERROR, item.reason))
                        if item.reason.startswith("truncated"):
                            source_errors.append({"source": spec.path, "reason": item.reason})
                    else:
                        result = label_frame(item, ctx, backends, cfg, unit.shard_id)
                        result.row["decode_ms"] = decode_ms
                        writer.add_row(result.row)
                        if result.sample is not None:
                            writer.add_sample(result.sample)
                    t_dec = time.perf_counter()
            except SourceReadError as exc:
                source_error(f"source_unreadable: {exc}")
        def by_reason(status: str) -> dict[str, int]:
            out: dict[str, int] = {}
            for r in writer.rows:
                if r["status"] == status:
                    out[r["reason_code"]] = out.get(r["reason_code"], 0) + 1
            return dict(sorted(out.items()))

        statuses = [r["status"] for r in writer.rows]
        return writer.finish(
            {
                "frames_kept": statuses.count(FrameStatus.KEPT.value),
                "frames_rejected": statuses.count(FrameStatus.REJECTED.value),
                "frames_error": statuses.count(FrameStatus.ERROR.value),
                "rejected_by_reason": by_reason(FrameStatus.REJECTED.value),
                "errors_by_reason": by_reason(FrameStatus.ERROR.value),
                "source_errors": source_errors,
                "backends": backends.identities(),
                "elapsed_s": round(time.perf_counter() - started, 3),
            }
        )
