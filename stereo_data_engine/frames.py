"""Frames: decode a source into rectified-or-not stereo pairs, streaming.

Video is decoded with OpenCV's FFmpeg backend one frame at a time (never a
whole video in memory); frames between samples are ``grab()``-bed, not
converted. Packed layouts are split into eyes here, so everything downstream
sees two ``(H, W, 3)`` RGB images.

Also here: the two cheap per-frame gates that run before any model, the
near-duplicate check (static camera) and the blur check.
"""

from __future__ import annotations

import math
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from .sources import SourceSpec, list_image_pairs


class SourceReadError(RuntimeError):
    """The whole source cannot be read (missing, not a video, bad layout)."""


@dataclass(frozen=True)
class SourceInfo:
    """What probing a source tells before decoding it.

    ``num_frames`` counts frames in the source (video: the container's count,
    which can be wrong for damaged files; image folder: the pairs); ``None``
    when unknown. ``eye_size`` is (width, height) of one eye after the layout
    is undone.
    """

    num_frames: int | None
    fps: float | None
    eye_size: tuple[int, int] | None


@dataclass(frozen=True)
class StereoFrame:
    """One decoded pair. left/right: uint8 (H, W, 3) RGB."""

    frame_index: int
    timestamp_s: float | None
    left: np.ndarray
    right: np.ndarray
    stem: str | None = None  # left image file stem (image-pair folders)


@dataclass(frozen=True)
class FrameReadError:
    """One frame that could not be decoded; the source goes on."""

    frame_index: int
    timestamp_s: float | None
    reason: str
    stem: str | None = None


def _open_video(path: str) -> cv2.VideoCapture:
    if not Path(path).exists():
        raise SourceReadError(f"{path}: no such file")
    if Path(path).is_dir():
        raise SourceReadError(f"{path}: is a folder without left/ and right/ subfolders")
    cap = cv2.VideoCapture(path, cv2.CAP_FFMPEG)
    if not cap.isOpened():
        raise SourceReadError(f"{path}: cannot open as video (unreadable, truncated or not a video file)")
    return cap


def eye_size_for_layout(frame_w: int, frame_h: int, layout: str, path: str = "") -> tuple[int, int]:
    """(width, height) of one eye of a packed frame; raises on odd sizes."""
    if layout in ("sbs", "sbs-half") and frame_w % 2:
        raise SourceReadError(f"{path}: odd side-by-side width {frame_w} (each eye must be W/2)")
    if layout in ("tb", "tb-half") and frame_h % 2:
        raise SourceReadError(f"{path}: odd top-bottom height {frame_h} (each eye must be H/2)")
    return {
        "sbs": (frame_w // 2, frame_h),
        "sbs-half": (frame_w, frame_h),
        "tb": (frame_w, frame_h // 2),
        "tb-half": (frame_w, frame_h),
    }[layout]


def split_packed(frame_rgb: np.ndarray, layout: str, swap_eyes: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Split one packed frame (H, W, 3) into (left, right) eyes.

    Half layouts are stretched back to the full frame size (each eye was
    squeezed to half its width or height when packed).
    """
    h, w = frame_rgb.shape[:2]
    if layout in ("sbs", "sbs-half"):
        a, b = frame_rgb[:, : w // 2], frame_rgb[:, w // 2 :]
    elif layout in ("tb", "tb-half"):
        a, b = frame_rgb[: h // 2], frame_rgb[h // 2 :]
    else:
        raise ValueError(f"unknown layout {layout!r}")
    if layout.endswith("-half"):
        a = cv2.resize(a, (w, h), interpolation=cv2.INTER_LINEAR)
        b = cv2.resize(b, (w, h), interpolation=cv2.INTER_LINEAR)
    else:
        a, b = np.ascontiguousarray(a), np.ascontiguousarray(b)
    return (b, a) if swap_eyes else (a, b)


@contextmanager
def _local_source(spec: SourceSpec) -> Iterator[SourceSpec]:
    """``spec`` with remote (fsspec URL) paths replaced by local copies for
    the duration of the block; a source that cannot be fetched is a
    :class:`SourceReadError`."""
    from .storage import is_output_full, is_url, local_copy

    if not is_url(spec.path) and not (spec.right and is_url(spec.right)):
        yield spec
        return
    with ExitStack() as stack:
        try:
            path = str(stack.enter_context(local_copy(spec.path)))
            right = str(stack.enter_context(local_copy(spec.right))) if spec.right else None
        except OSError as exc:
            if is_output_full(exc):
                raise
            raise SourceReadError(f"{spec.path}: cannot fetch ({exc})") from None
        yield replace(spec, path=path, right=right)


def probe_source(spec: SourceSpec) -> SourceInfo:
    """Frame count, fps and eye size, without decoding the whole source
    (a remote source is fetched to a local temporary copy first).

    Raises :class:`SourceReadError` with a one-line reason for sources that
    cannot be read at all.
    """
    with _local_source(spec) as local:
        return _probe_local(local)


def _probe_local(spec: SourceSpec) -> SourceInfo:
    if spec.kind == "image-folder":
        pairs = list_image_pairs(Path(spec.path))
        return SourceInfo(num_frames=len(pairs), fps=None, eye_size=None)
    cap = _open_video(spec.path)
    try:
        fps = cap.get(cv2.CAP_PROP_FPS) or None
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        fw, fh = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    finally:
        cap.release()
    if spec.kind == "video-pair":
        assert spec.right is not None
        rcap = _open_video(spec.right)
        try:
            rcount = int(rcap.get(cv2.CAP_PROP_FRAME_COUNT))
            rw, rh = int(rcap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(rcap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        finally:
            rcap.release()
        if (rw, rh) != (fw, fh):
            raise SourceReadError(f"{spec.path}: left eye is {fw}x{fh} but right eye file {spec.right} is {rw}x{rh}")
        count = min(count, rcount) if count > 0 and rcount > 0 else max(count, rcount)
        size = (fw, fh)
    else:
        size = eye_size_for_layout(fw, fh, spec.layout, spec.path)
    return SourceInfo(num_frames=count if count > 0 else None, fps=fps if fps and fps > 0 else None, eye_size=size)


def frame_range_for_times(info: SourceInfo, start_s: float | None, end_s: float | None, path: str) -> tuple[int, int | None]:
    """[first, end) frame indices for --start/--end seconds (end None = open)."""
    if start_s is None and end_s is None:
        return 0, info.num_frames
    if info.fps is None:
        raise SourceReadError(f"{path}: --start/--end need a frame rate, and this source has none")
    first = max(0, math.ceil((start_s or 0.0) * info.fps - 1e-9))
    end = info.num_frames
    if end_s is not None:
        end_by_time = math.floor(end_s * info.fps - 1e-9) + 1
        end = end_by_time if end is None else min(end, end_by_time)
    return first, end


def _bgr_to_rgb(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def iter_frames(
    spec: SourceSpec, frame_indices: range, *, expected_end: int | None
) -> Iterator[StereoFrame | FrameReadError]:
    """Decode the frames of ``frame_indices`` (a ``range`` with the sampling
    stride as its step) in order.

    A video that ends before ``expected_end`` (the frame count the plan was
    made from) yields one :class:`FrameReadError` with reason
    ``truncated: ...`` for the first missing frame, then stops.
    """
    if len(frame_indices) == 0:
        return
    with _local_source(spec) as local:
        if local.kind == "image-folder":
            yield from _iter_image_pairs(local, frame_indices)
        else:
            yield from _iter_video(local, frame_indices, expected_end)


def _iter_image_pairs(spec: SourceSpec, frame_indices: range) -> Iterator[StereoFrame | FrameReadError]:
    pairs = list_image_pairs(Path(spec.path))
    for idx in frame_indices:
        if idx >= len(pairs):
            return
        lp, rp = pairs[idx]
        stem = lp.stem
        missing = [p for p in (lp, rp) if not p.exists()]
        if missing:
            yield FrameReadError(idx, None, f"missing_pair: {missing[0]} has no partner", stem)
            continue
        left, right = cv2.imread(str(lp), cv2.IMREAD_COLOR), cv2.imread(str(rp), cv2.IMREAD_COLOR)
        bad = lp if left is None else rp if right is None else None
        if bad is not None:
            yield FrameReadError(idx, None, f"unreadable_image: {bad}", stem)
            continue
        if left.shape != right.shape:
            yield FrameReadError(
                idx, None,
                f"size_mismatch: {lp.name} left {left.shape[1]}x{left.shape[0]} vs right {right.shape[1]}x{right.shape[0]}",
                stem,
            )
            continue
        yield StereoFrame(idx, None, _bgr_to_rgb(left), _bgr_to_rgb(right), stem)


def _iter_video(spec: SourceSpec, frame_indices: range, expected_end: int | None) -> Iterator[StereoFrame | FrameReadError]:
    caps = [_open_video(spec.path)]
    if spec.kind == "video-pair":
        assert spec.right is not None
        caps.append(_open_video(spec.right))
    try:
        fps = caps[0].get(cv2.CAP_PROP_FPS) or 0.0
        first = frame_indices.start
        if first > 0:
            for cap in caps:
                cap.set(cv2.CAP_PROP_POS_FRAMES, first)
        pos = first
        for idx in frame_indices:
            # Skip to idx: grab() demuxes/decodes without the colour conversion.
            ok = True
            while pos < idx and ok:
                ok = all(cap.grab() for cap in caps)
                pos += 1
            ok = ok and all(cap.grab() for cap in caps)
            images = [cap.retrieve()[1] for cap in caps] if ok else []
            pos += 1
            ts = idx / fps if fps > 0 else None
            if not ok or any(img is None for img in images):
                if expected_end is not None and idx < expected_end:
                    yield FrameReadError(
                        idx, ts, f"truncated: decoding stopped at frame {idx} of {expected_end} expected"
                    )
                return
            if spec.kind == "video-pair":
                left, right = _bgr_to_rgb(images[0]), _bgr_to_rgb(images[1])
                if spec.swap_eyes:
                    left, right = right, left
            else:
                left, right = split_packed(_bgr_to_rgb(images[0]), spec.layout, spec.swap_eyes)
            yield StereoFrame(idx, ts, left, right)
    finally:
        for cap in caps:
            cap.release()


# ----------------------------------------------------------------- gates
_GATE_WIDTH = 480  # gates run on a fixed-width grey copy: thresholds do not depend on resolution


def _gate_grey(image: np.ndarray) -> np.ndarray:
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    h, w = grey.shape
    if w > _GATE_WIDTH:
        grey = cv2.resize(grey, (_GATE_WIDTH, max(1, round(h * _GATE_WIDTH / w))), interpolation=cv2.INTER_AREA)
    return grey


def sharpness_score(image: np.ndarray) -> float:
    """Variance of the Laplacian of the grey image at 480 px width: low for
    blurred frames. image: uint8 (H, W, 3) RGB."""
    return float(cv2.Laplacian(_gate_grey(image), cv2.CV_32F).var())


def thumbnail(image: np.ndarray) -> np.ndarray:
    """64×36 float32 grey thumbnail used by the near-duplicate check."""
    return cv2.resize(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), (64, 36), interpolation=cv2.INTER_AREA).astype(np.float32)


def frame_change(previous_thumb: np.ndarray | None, thumb: np.ndarray) -> float | None:
    """Mean absolute grey-level change between consecutive sampled frames
    (0–255 scale); None for the first frame of a work unit."""
    if previous_thumb is None:
        return None
    return float(np.mean(np.abs(thumb - previous_thumb)))
