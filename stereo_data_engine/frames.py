"""Frames: decode a source into rectified-or-not stereo pairs, streaming.

Video is decoded with OpenCV's FFmpeg backend one frame at a time (never a
whole video in memory); frames between samples are ``grab()``-bed, not
converted; a shard that starts mid-video seeks there and verifies the seek
by timestamp (:func:`_open_at`). A remote video is decoded by the same
backend from a stream of ranged reads, so a shard fetches about its own
segment's bytes (:func:`iter_frames`). Packed layouts are split into eyes here, so
everything downstream sees two ``(H, W, 3)`` uint8 RGB images. Image files
are read as bytes and decoded by ``cv2.imdecode`` (any file name; 16-bit
data scaled by its real bit depth; alpha dropped, grey made 3-channel). An
image or frame that cannot be used is a :class:`FrameReadError` for that
frame only; a source that cannot be read at all is a :class:`SourceReadError`.

Also here: the two cheap per-frame gates that run before any model, the
near-duplicate check (static camera) and the blur check.
"""

from __future__ import annotations

import errno
import logging
import math
import os
import tempfile
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from .sources import SourceSpec, display_path, is_symlink_loop, list_image_pairs

log = logging.getLogger(__name__)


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


def _open_by_descriptor(path: str) -> cv2.VideoCapture:
    fd = os.open(os.fsencode(path), os.O_RDONLY)
    try:
        if os.path.isdir("/proc/self/fd"):
            return cv2.VideoCapture(f"/proc/self/fd/{fd}", cv2.CAP_FFMPEG)
        with tempfile.TemporaryDirectory() as tmp:  # no /proc: a link with an ASCII name
            link = os.path.join(tmp, "source" + "".join(c for c in Path(path).suffix if c.isascii()))
            os.symlink(os.fsencode(path), os.fsencode(link))
            return cv2.VideoCapture(link, cv2.CAP_FFMPEG)
    finally:
        os.close(fd)


def _open_video(path: str) -> cv2.VideoCapture:
    shown = display_path(path)
    if is_symlink_loop(path):
        raise SourceReadError(f"{shown}: is a symlink loop (the link points back at itself)")
    if not Path(path).exists():
        raise SourceReadError(f"{shown}: no such file")
    if Path(path).is_dir():
        loops = [f"{side}/" for side in ("left", "right") if is_symlink_loop(Path(path) / side)]
        if loops:
            raise SourceReadError(f"{shown}: {' and '.join(loops)} is a symlink loop (the link points back at itself)")
        raise SourceReadError(f"{shown}: is a folder without left/ and right/ subfolders")
    try:
        path.encode("utf-8")
        cap = cv2.VideoCapture(path, cv2.CAP_FFMPEG)
    except UnicodeEncodeError:
        # OpenCV crashes natively on a name that is not UTF-8: hand FFmpeg
        # the open file through /proc instead (it opens its own descriptor).
        cap = _open_by_descriptor(path)
    if not cap.isOpened():
        raise SourceReadError(f"{shown}: cannot open as video (unreadable, truncated or not a video file)")
    return cap


class _StreamUnusable(Exception):
    """A remote source cannot be decoded from a stream here (why: ``str()``);
    the caller falls back to a whole copy."""


def _open_stream(stream) -> cv2.VideoCapture:
    """A capture decoding ``stream`` (a :class:`~stereo_data_engine.storage.RemoteStream`)
    from its start, by OpenCV's FFmpeg backend through a custom I/O context
    (OpenCV >= 4.11). Raises :class:`SourceReadError` when the object cannot
    be fetched, :class:`_StreamUnusable` when FFmpeg cannot open the stream."""
    stream.error = None
    stream.seek(0)
    cap = cv2.VideoCapture(stream, cv2.CAP_FFMPEG, [])
    if not cap.isOpened():
        cap.release()
        if isinstance(stream.error, (FileNotFoundError, PermissionError)):
            raise SourceReadError(f"{display_path(stream.url)}: cannot fetch ({stream.error})")
        raise _StreamUnusable(f"reading failed: {stream.error}" if stream.error is not None
                              else "FFmpeg cannot open it as a stream")
    return cap


def _capture(path: str, stream=None) -> cv2.VideoCapture:
    return _open_video(path) if stream is None else _open_stream(stream)


def eye_size_for_layout(frame_w: int, frame_h: int, layout: str, path: str = "") -> tuple[int, int]:
    """(width, height) of one eye of a packed frame; raises on odd sizes."""
    if layout in ("sbs", "sbs-half") and frame_w % 2:
        raise SourceReadError(f"{display_path(path)}: odd side-by-side width {frame_w} (each eye must be W/2)")
    if layout in ("tb", "tb-half") and frame_h % 2:
        raise SourceReadError(f"{display_path(path)}: odd top-bottom height {frame_h} (each eye must be H/2)")
    return {
        "sbs": (frame_w // 2, frame_h),
        "sbs-half": (frame_w, frame_h),
        "tb": (frame_w, frame_h // 2),
        "tb-half": (frame_w, frame_h),
    }[layout]


def split_packed(frame: np.ndarray, layout: str, swap_eyes: bool = False, *,
                 from_bgr: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Split one packed frame (H, W, 3) into (left, right) eyes, contiguous
    RGB arrays.

    Half layouts are stretched back to the full frame size (each eye was
    squeezed to half its width or height when packed). ``from_bgr``: the
    frame is as OpenCV decodes it (BGR); each eye is converted as it is cut
    out, which writes it contiguous in the same pass (converting the whole
    frame and then copying the halves out costs three passes).
    """
    h, w = frame.shape[:2]
    if layout in ("sbs", "sbs-half"):
        a, b = frame[:, : w // 2], frame[:, w // 2 :]
    elif layout in ("tb", "tb-half"):
        a, b = frame[: h // 2], frame[h // 2 :]
    else:
        raise ValueError(f"unknown layout {layout!r}")
    if layout.endswith("-half"):  # per-channel interpolation: converting before or after is the same
        a = cv2.resize(a, (w, h), interpolation=cv2.INTER_LINEAR)
        b = cv2.resize(b, (w, h), interpolation=cv2.INTER_LINEAR)
    if from_bgr:
        a, b = _bgr_to_rgb(a), _bgr_to_rgb(b)
    elif not layout.endswith("-half"):
        a, b = np.ascontiguousarray(a), np.ascontiguousarray(b)
    return (b, a) if swap_eyes else (a, b)


@contextmanager
def local_source(spec: SourceSpec) -> Iterator[SourceSpec]:
    """``spec`` with remote (fsspec URL) paths replaced by local copies for
    the duration of the block, from the per-machine source cache
    (:func:`~stereo_data_engine.storage.cached_source`: the shards of one
    source on one machine fetch it once); a source that cannot be fetched
    is a :class:`SourceReadError`."""
    from .storage import cached_source, is_output_full, is_url

    if not is_url(spec.path) and not (spec.right and is_url(spec.right)):
        yield spec
        return
    with ExitStack() as stack:
        try:
            path = str(stack.enter_context(cached_source(spec.path)))
            right = str(stack.enter_context(cached_source(spec.right))) if spec.right else None
        except OSError as exc:
            if is_output_full(exc):
                raise
            raise SourceReadError(f"{display_path(spec.path)}: cannot fetch ({exc})") from None
        yield replace(spec, path=path, right=right)


def probe_source(spec: SourceSpec) -> SourceInfo:
    """Frame count, fps and eye size, without decoding the whole source.

    A remote video is probed where it lies (:func:`probe_remote_video`:
    the container's header through ranged reads); a remote image-pair
    folder by listing it. A remote video whose container does not state
    its frame count (MKV, MPEG-TS, AVI without an index) is probed as a
    local file is -- by OpenCV, which estimates the count from the
    duration -- on a stream of ranged reads (the header, and for MPEG-TS
    the end of the file), so the plan is the same as for a local copy.
    Only where that cannot work (see :func:`iter_frames`) or with
    ``SDE_REMOTE_SOURCES=cache`` is the video fetched (into the source
    cache, where its shards then find it) and probed locally.

    Raises :class:`SourceReadError` with a one-line reason for sources that
    cannot be read at all.
    """
    from .storage import RemoteStream, is_output_full, is_url

    remote = is_url(spec.path) or bool(spec.right and is_url(spec.right))
    if remote and spec.kind == "image-folder":
        return SourceInfo(num_frames=_remote_pair_count(spec.path), fps=None, eye_size=None)
    if remote:
        with ExitStack() as stack:  # one stream per file for both probes: the second reuses the ranges read
            try:
                streams = [stack.enter_context(RemoteStream(p)) if p and is_url(p) else None
                           for p in (spec.path, spec.right)]
                left = probe_remote_video(spec.path, streams[0])
                right = probe_remote_video(spec.right, streams[1]) if spec.right else None
            except SourceReadError:
                raise
            except OSError as exc:
                if is_output_full(exc):
                    raise
                raise SourceReadError(f"{display_path(spec.path)}: cannot fetch ({exc})") from None
            if left is not None and (spec.right is None or right is not None):
                return _info_from_probes(spec, left, right)
            if all(s is None or s.error is None for s in streams):  # (ranged reads failed: fetch it)
                streamed = _probe_streamed(spec, streams)
                if streamed is not None:
                    return streamed
    with local_source(spec) as local:
        return _probe_local(local)


def _probe_streamed(spec: SourceSpec, streams: list) -> SourceInfo | None:
    """:func:`_probe_local` on the remote files' streams (OpenCV's FFmpeg on
    :class:`~stereo_data_engine.storage.RemoteStream`); None where
    streaming is off or cannot work here."""
    from .storage import remote_source_mode

    if remote_source_mode() != "stream" or not hasattr(cv2, "IStreamReader") or display_path(spec.path) in _UNSTREAMABLE:
        return None
    try:
        return _probe_local(spec, streams)
    except _StreamUnusable:
        return None


@dataclass(frozen=True)
class VideoProbe:
    """What a container header says: frame count, fps, frame size."""

    num_frames: int
    fps: float | None
    size: tuple[int, int]


def probe_remote_video(url: str, stream=None) -> VideoProbe | None:
    """Probe a remote video through a file object with ranged reads
    (``stream``: a :class:`~stereo_data_engine.storage.RemoteStream` of
    ``url`` to use, else one is opened).

    Library choice: PyAV (FFmpeg's demuxer on a Python file object) for the
    probe only, since it reads the header without decoding a frame; the
    pixels are decoded by OpenCV's FFmpeg backend (see :func:`iter_frames`),
    the decoder of a local run, so a remote run's samples are
    byte-identical to a local run's. The values are those OpenCV reports: ``nb_frames`` of the
    first video stream, its average frame rate (else FFmpeg's guess), the
    coded width and height. ``None`` (the caller fetches the file) when the
    container does not state the frame count, the stream is rotated
    (OpenCV would report the rotated size), or ranged reads fail (an HTTP
    server without range requests)."""
    import av

    from .storage import RemoteStream

    shown = display_path(url)
    with ExitStack() as stack:
        fh = stream if stream is not None else stack.enter_context(RemoteStream(url))
        fh.error = None
        fh.seek(0)
        try:
            container = av.open(fh, mode="r")
        except (av.FFmpegError, ValueError) as exc:
            if isinstance(fh.error, (FileNotFoundError, PermissionError)):
                raise fh.error from None
            if fh.error is not None:
                return None  # ranged reads failed (a server without them): the caller fetches the file
            raise SourceReadError(f"{shown}: cannot open as video (unreadable, truncated or not a video file: {exc})") from None
        if fh.error is not None:  # opened on what was read before a failure: not to be trusted
            container.close()
            if isinstance(fh.error, (FileNotFoundError, PermissionError)):
                raise fh.error
            return None
        try:
            if not container.streams.video:
                raise SourceReadError(f"{shown}: cannot open as video (no video stream)")
            stream = container.streams.video[0]
            rate = stream.average_rate or stream.guessed_rate
            rotated = str(stream.metadata.get("rotate", "0")).strip() not in ("", "0")
            count, size = int(stream.frames or 0), (int(stream.codec_context.width), int(stream.codec_context.height))
        finally:
            container.close()
    if count <= 0 or rotated or min(size) <= 0:
        return None
    fps = float(rate) if rate else None
    return VideoProbe(count, fps if fps and fps > 0 else None, size)


def _info_from_probes(spec: SourceSpec, left: VideoProbe, right: VideoProbe | None) -> SourceInfo:
    """:class:`SourceInfo` from header probes, by the rules of :func:`_probe_local`."""
    count, (fw, fh) = left.num_frames, left.size
    if spec.kind == "video-pair":
        assert right is not None
        if right.size != left.size:
            raise SourceReadError(f"{display_path(spec.path)}: left eye is {fw}x{fh} but right eye file "
                                  f"{display_path(spec.right)} is {right.size[0]}x{right.size[1]}")
        count = min(count, right.num_frames)
        size = (fw, fh)
    else:
        size = eye_size_for_layout(fw, fh, spec.layout, spec.path)
    return SourceInfo(num_frames=count, fps=left.fps, eye_size=size)


def _remote_pair_count(url: str) -> int:
    """Pairs of a remote image-pair folder, by listing ``left/`` and
    ``right/`` (the names :func:`~stereo_data_engine.sources.list_image_pairs`
    would pair; nothing is fetched)."""
    return len(_remote_image_pairs(url)[1])


def _remote_image_pairs(url: str) -> tuple[object, list[tuple[str, str | None, str | None]]]:
    """(fsspec filesystem, [(file name, left path or None, right path or
    None)]) of a remote image-pair folder, sorted by name as
    :func:`~stereo_data_engine.sources.list_image_pairs` sorts a local one
    (None: that eye has no file of the name)."""
    from .sources import IMAGE_EXTENSIONS
    from .storage import filesystem, normalize_location

    fs, root = filesystem(normalize_location(url))
    exts = set(IMAGE_EXTENSIONS)
    sides: list[dict[str, str]] = []
    try:
        for side in ("left", "right"):
            found = {}
            for entry in fs.ls(f"{root.rstrip('/')}/{side}", detail=True):
                name = entry["name"].rstrip("/").rsplit("/", 1)[-1]
                if entry.get("type") == "file" and os.path.splitext(name)[1].lower() in exts:
                    found[name] = entry["name"]
            sides.append(found)
    except OSError as exc:
        raise SourceReadError(f"{display_path(url)}: cannot list ({exc})") from None
    lefts, rights = sides
    return fs, [(n, lefts.get(n), rights.get(n)) for n in sorted(set(lefts) | set(rights))]


def _probe_local(spec: SourceSpec, streams: list | None = None) -> SourceInfo:
    """:class:`SourceInfo` as OpenCV reports it for local files (or, where
    ``streams`` has one, for the left / right file's stream)."""
    if spec.kind == "image-folder":
        pairs = list_image_pairs(Path(spec.path))
        return SourceInfo(num_frames=len(pairs), fps=None, eye_size=None)
    streams = streams or [None, None]
    cap = _capture(spec.path, streams[0])
    try:
        fps = cap.get(cv2.CAP_PROP_FPS) or None
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        fw, fh = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    finally:
        cap.release()
    if spec.kind == "video-pair":
        assert spec.right is not None
        rcap = _capture(spec.right, streams[1])
        try:
            rcount = int(rcap.get(cv2.CAP_PROP_FRAME_COUNT))
            rw, rh = int(rcap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(rcap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        finally:
            rcap.release()
        if (rw, rh) != (fw, fh):
            raise SourceReadError(f"{display_path(spec.path)}: left eye is {fw}x{fh} but right eye file "
                                  f"{display_path(spec.right)} is {rw}x{rh}")
        count = min(count, rcount) if count > 0 and rcount > 0 else max(count, rcount)
        size = (fw, fh)
    else:
        size = eye_size_for_layout(fw, fh, spec.layout, spec.path)
    return SourceInfo(num_frames=count if count > 0 else None, fps=fps if fps and fps > 0 else None, eye_size=size)


def first_pair_size(spec: SourceSpec) -> tuple[int, int] | None:
    """(width, height) of the first readable left image of an image-pair
    folder (a local path or a URL: only that image is fetched), decoding
    that one image; None if there is none."""
    from .storage import is_url

    if is_url(spec.path):
        fs, pairs = _remote_image_pairs(spec.path)
        for name, left, _ in pairs:
            if left is None:
                continue
            try:
                img, _ = _decode_image_data(fs.cat_file(left), _remote_shown(spec.path, "left", name))
            except (ImageReadError, FileNotFoundError):
                continue
            except OSError as exc:
                raise SourceReadError(f"{display_path(spec.path)}: cannot fetch ({exc})") from None
            return img.shape[1], img.shape[0]
        return None
    for left, _ in list_image_pairs(Path(spec.path)):
        try:
            img, _ = _decode_image(left)
        except ImageReadError:
            continue
        return img.shape[1], img.shape[0]
    return None


def frame_range_for_times(info: SourceInfo, start_s: float | None, end_s: float | None, path: str) -> tuple[int, int | None]:
    """[first, end) frame indices for --start/--end seconds (end None = open)."""
    if start_s is None and end_s is None:
        return 0, info.num_frames
    if info.fps is None:
        raise SourceReadError(f"{display_path(path)}: --start/--end need a frame rate, and this source has none")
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

    Remote sources (``SDE_REMOTE_SOURCES=stream``, the default) are read
    where they lie, only the parts this range needs: an image-pair folder
    one pair of files at a time; a video by OpenCV's FFmpeg backend from a
    :class:`~stereo_data_engine.storage.RemoteStream` (ranged reads), which
    seeks to the range's first frame as in a local file, so a shard that
    starts mid-video fetches the container header, its own frames and the
    frames back to their keyframe, not the file. Decoder choice: OpenCV's
    FFmpeg for local and remote alike (OpenCV >= 4.11 decodes from a Python
    stream), so a remote run's samples are byte-identical to a local run's
    and the timestamp-verified seek (:func:`_open_at`) is the same code;
    PyAV could read the stream too, but would be a second decoder whose
    frames (colour conversion, seeking) need not match OpenCV's. FFmpeg's
    own HTTP reader on a signed URL was not used: it needs a signing
    filesystem (S3, GCS) and issues open-ended range requests. A video
    already in the machine's source cache (planning fetched it, see
    :func:`probe_source`) is read from there. Where the
    stream cannot work -- OpenCV older than 4.11, a server without ranged
    reads, a container FFmpeg cannot open from a stream -- the source is
    fetched whole into the cache as with ``SDE_REMOTE_SOURCES=cache``, with
    one warning per source per process.
    """
    if len(frame_indices) == 0:
        return
    from .storage import is_url, remote_source_mode

    if (is_url(spec.path) or bool(spec.right and is_url(spec.right))) and remote_source_mode() == "stream":
        if spec.kind == "image-folder":
            yield from _iter_remote_image_pairs(spec, frame_indices)
            return
        if display_path(spec.path) not in _UNSTREAMABLE:
            streamed = _iter_remote_video(spec, frame_indices, expected_end)
            try:
                first = next(streamed, None)
            except _StreamUnusable as exc:
                _warn_fallback(spec, str(exc))
            else:
                if first is not None:
                    yield first
                    yield from streamed
                return
    with local_source(spec) as local:
        if local.kind == "image-folder":
            yield from _iter_image_pairs(local, frame_indices)
        else:
            yield from _iter_video(local, frame_indices, expected_end)


_UNSTREAMABLE: set[str] = set()  # sources this process found it cannot stream: read from the cache from then on


def _warn_fallback(spec: SourceSpec, why: str) -> None:
    shown = display_path(spec.path)
    if shown not in _UNSTREAMABLE:
        _UNSTREAMABLE.add(shown)
        log.warning("%s: cannot stream the source (%s); fetching it whole into this machine's source cache instead",
                    shown, why)


def _iter_remote_video(spec: SourceSpec, frame_indices: range,
                       expected_end: int | None) -> Iterator[StereoFrame | FrameReadError]:
    """:func:`_iter_video` on remote files through
    :class:`~stereo_data_engine.storage.RemoteStream` (or the machine's
    cached copy when it holds one). Raises :class:`_StreamUnusable` before
    its first item when streaming cannot work here."""
    from .storage import RemoteStream, StorageError, cached_source, is_url

    with ExitStack() as stack:
        paths = [spec.path] + ([spec.right] if spec.right else [])
        try:
            cached = [stack.enter_context(cached_source(p, fetch=False)) for p in paths]
        except (FileNotFoundError, PermissionError) as exc:
            raise SourceReadError(f"{display_path(spec.path)}: cannot fetch ({exc})") from None
        if all(c is not None for c in cached):
            local = replace(spec, path=str(cached[0]), right=str(cached[1]) if spec.right else None)
            yield from _iter_video(local, frame_indices, expected_end)
            return
        stack.close()
        if not hasattr(cv2, "IStreamReader"):
            raise _StreamUnusable(f"OpenCV {cv2.__version__} cannot decode from a stream; 4.11 or later can")
        streams = []
        for p in paths:
            if not is_url(p):
                streams.append(None)
                continue
            try:
                streams.append(stack.enter_context(RemoteStream(p)))
            except (FileNotFoundError, PermissionError) as exc:
                raise SourceReadError(f"{display_path(p)}: cannot fetch ({exc})") from None
            except StorageError as exc:
                raise _StreamUnusable(str(exc).split(": ", 1)[-1]) from None
            except (OSError, ValueError) as exc:
                raise _StreamUnusable(f"cannot open a stream: {exc}") from None
        yield from _iter_video(spec, frame_indices, expected_end, streams)


def _iter_image_pairs(spec: SourceSpec, frame_indices: range) -> Iterator[StereoFrame | FrameReadError]:
    pairs = list_image_pairs(Path(spec.path))
    for idx in frame_indices:
        if idx >= len(pairs):
            return
        lp, rp = pairs[idx]
        stem = lp.stem
        missing = [p for p in (lp, rp) if not _lexists(p)]
        if missing:
            yield FrameReadError(idx, None, f"missing_pair: {display_path(missing[0])} has no partner", stem)
            continue
        try:
            left, right = read_image_pair(lp, rp)
        except ImageReadError as exc:
            yield FrameReadError(idx, None, str(exc), stem)
            continue
        yield _pair_frame(idx, lp.name, left, right, stem)


def _pair_frame(idx: int, name: str, left: np.ndarray, right: np.ndarray, stem: str) -> StereoFrame | FrameReadError:
    """The decoded pair of image ``name`` as a frame, or its ``size_mismatch`` error."""
    if left.shape != right.shape:
        return FrameReadError(idx, None, f"size_mismatch: {display_path(name)} left {left.shape[1]}x{left.shape[0]} "
                                         f"vs right {right.shape[1]}x{right.shape[0]}", stem)
    return StereoFrame(idx, None, left, right, stem)


def _remote_shown(url: str, side: str, name: str) -> str:
    """The URL of file ``name`` of eye ``side`` of the remote folder ``url``, for messages."""
    from .storage import normalize_location

    return display_path(f"{normalize_location(url).rstrip('/')}/{side}/{name}")


def _iter_remote_image_pairs(spec: SourceSpec, frame_indices: range) -> Iterator[StereoFrame | FrameReadError]:
    """:func:`_iter_image_pairs` of a remote folder: listed once, then only
    the pairs of ``frame_indices`` fetched (both eyes' files at once),
    decoded as a local pair is, messages naming the files' URLs. A file
    gone since the listing is that frame's error; any other fetch failure
    ends the source (:class:`SourceReadError`)."""
    fs, pairs = _remote_image_pairs(spec.path)
    for idx in frame_indices:
        if idx >= len(pairs):
            return
        name, lp, rp = pairs[idx]
        stem = Path(name).stem
        if lp is None or rp is None:
            missing = _remote_shown(spec.path, "left" if lp is None else "right", name)
            yield FrameReadError(idx, None, f"missing_pair: {missing} has no partner", stem)
            continue
        got = fs.cat_ranges([lp, rp], None, None, on_error="return")  # concurrent on object stores; no globbing
        data = []
        for value, side in zip(got, ("left", "right")):
            if isinstance(value, (FileNotFoundError, PermissionError)):
                value = ImageReadError(f"unreadable_image: {_remote_shown(spec.path, side, name)}: {value}")
            elif not isinstance(value, bytes):
                raise SourceReadError(f"{display_path(spec.path)}: cannot fetch ({value})")
            data.append(value)
        try:
            for value in data:
                if isinstance(value, ImageReadError):
                    raise value
            left, right = _decode_pair(_decode_image_data(data[0], _remote_shown(spec.path, "left", name)),
                                       _decode_image_data(data[1], _remote_shown(spec.path, "right", name)))
        except ImageReadError as exc:
            yield FrameReadError(idx, None, str(exc), stem)
            continue
        yield _pair_frame(idx, name, left, right, stem)


# ----------------------------------------------------------------- images
class ImageReadError(ValueError):
    """One image file cannot be used; ``str()`` is ``"<reason_code>: <detail>"``."""


_BIT_DEPTHS = (8, 10, 12, 14, 16)  # candidate bit depths of 16-bit samples (see effective_bit_depth)


def _lexists(path: Path) -> bool:
    return os.path.lexists(os.fsencode(path))


def _read_bytes(path: Path) -> bytes:
    """The file's bytes, opened by its byte name (OpenCV's readers cannot
    take a name that is not UTF-8 and crash natively on one)."""
    try:
        with open(os.fsencode(path), "rb") as fh:
            return fh.read()
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise ImageReadError(f"unreadable_image: {display_path(path)} is a symlink loop") from None
        raise ImageReadError(f"unreadable_image: {display_path(path)}: {exc.strerror or exc}") from None


def _jpeg_is_truncated(data: bytes) -> bool:
    """True when a JPEG's entropy-coded data has no end-of-image marker.

    libjpeg can decode a truncated file, filling the missing rows with grey
    with only a warning (OpenCV 4 returns that image); a torn image must not
    become a stereo pair. The marker segments before the first start-of-scan
    are skipped by their lengths (an EXIF thumbnail carries its own FFD9),
    then FFD9 is searched for: entropy-coded data never contains it (0xFF
    is byte-stuffed), and data appended after the image (motion photos)
    does not matter. Headers it cannot follow are left to the decoder.
    """
    pos = 2
    n = len(data)
    while pos + 4 <= n:
        if data[pos] != 0xFF:
            return False  # stray bytes between segments: libjpeg copes, so let it judge
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker == 0xD9:
            return True  # end of image before any scan
        if 0xD0 <= marker <= 0xD7 or marker == 0x01:
            pos += 2
            continue
        length = int.from_bytes(data[pos + 2 : pos + 4], "big")
        if marker == 0xDA:
            return data.find(b"\xff\xd9", pos + 2 + length) < 0
        pos += 2 + length
    return True


def _png_sbit(data: bytes) -> int | None:
    """The largest significant-bits value of a PNG's ``sBIT`` chunk (read
    from the chunk list before the image data), or None without one."""
    pos = 8
    while pos + 8 <= len(data):
        length = int.from_bytes(data[pos : pos + 4], "big")
        kind = data[pos + 4 : pos + 8]
        if kind == b"sBIT":
            body = data[pos + 8 : pos + 8 + length]
            return max(body) if body else None
        if kind in (b"IDAT", b"IEND"):
            return None
        pos += 12 + length
    return None


def effective_bit_depth(max_value: int, sbit: int | None = None) -> int:
    """Bits that 16-bit samples really use.

    Rule: a PNG ``sBIT`` of ``s < 16`` whose samples all fit in ``s`` bits
    means the data sit low-aligned in the 16-bit word (what machine-vision
    cameras write) -> ``s``. Otherwise (no sBIT, or samples above ``2**s``:
    the PNG-conforming, already full-range case) the depth is the smallest of
    8, 10, 12, 14, 16 bits that holds ``max_value``. Full-range 16-bit data
    (any sample >= 2**14) is therefore scaled as 16-bit; a 12-bit sensor's
    0..4095 as 12-bit instead of being squashed to 0..15.
    """
    if sbit is not None and 1 <= sbit < 16 and max_value < (1 << sbit):
        return int(sbit)
    for bits in _BIT_DEPTHS:
        if max_value < (1 << bits):
            return bits
    return 16


def _to_uint8(img: np.ndarray, bits: int) -> np.ndarray:
    """uint16 samples of ``bits`` significant bits -> uint8, full range."""
    scale = 255.0 / ((1 << bits) - 1)
    return np.clip(np.rint(img.astype(np.float32) * scale), 0, 255).astype(np.uint8)


def _decode_image(path: Path) -> tuple[np.ndarray, int | None]:
    """(image as decoded: uint8 or uint16 (H, W, 3) BGR, PNG sBIT or None).

    Colour: grey images become 3-channel, an alpha channel is dropped
    (OpenCV's IMREAD_COLOR); depth is kept (IMREAD_ANYDEPTH) so that 16-bit
    data can be scaled by its real bit depth."""
    return _decode_image_data(_read_bytes(path), display_path(path))


def _decode_image_data(data: bytes, shown: str) -> tuple[np.ndarray, int | None]:
    """:func:`_decode_image` of a file's bytes (``shown``: its name for messages)."""
    if not data:
        raise ImageReadError(f"unreadable_image: {shown} is empty (0 bytes)")
    if data[:2] == b"\xff\xd8" and _jpeg_is_truncated(data):
        raise ImageReadError(f"unreadable_image: {shown} is a truncated JPEG (no end-of-image marker)")
    try:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_ANYDEPTH)
    except cv2.error as exc:
        raise ImageReadError(f"unreadable_image: {shown}: {str(exc).strip().splitlines()[-1]}") from None
    if img is None:
        raise ImageReadError(f"unreadable_image: {shown} is not an image OpenCV can decode (corrupt, truncated "
                             "or not an image)")
    if img.dtype not in (np.uint8, np.uint16):
        raise ImageReadError(f"unsupported_image: {shown} has {img.dtype} samples (use 8- or 16-bit integer images)")
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    return img, _png_sbit(data) if data[:8] == b"\x89PNG\r\n\x1a\n" else None


def read_image_pair(left_path: Path, right_path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read one stereo pair as uint8 ``(H, W, 3)`` RGB.

    Bytes are read by Python (any file name) and decoded by ``cv2.imdecode``.
    Grey becomes 3 channels, alpha is dropped. 16-bit images are scaled to 8
    bits by their effective bit depth (:func:`effective_bit_depth`), one
    depth for both eyes so that they keep the same brightness. Raises
    :class:`ImageReadError` (``unreadable_image: ...``/``unsupported_image: ...``).
    """
    return _decode_pair(_decode_image(left_path), _decode_image(right_path))


def _decode_pair(left_decoded: tuple[np.ndarray, int | None],
                 right_decoded: tuple[np.ndarray, int | None]) -> tuple[np.ndarray, np.ndarray]:
    """:func:`read_image_pair` from the two :func:`_decode_image` results."""
    (left, sbit_l), (right, sbit_r) = left_decoded, right_decoded
    if left.dtype == np.uint16 or right.dtype == np.uint16:
        wide = [img for img in (left, right) if img.dtype == np.uint16]
        sbits = [s for s in (sbit_l, sbit_r) if s is not None]
        bits = effective_bit_depth(max(int(img.max()) for img in wide), max(sbits) if sbits else None)
        left, right = (_to_uint8(img, bits) if img.dtype == np.uint16 else img for img in (left, right))
    return _bgr_to_rgb(left), _bgr_to_rgb(right)


def _open_at(path: str, first: int, stream=None) -> cv2.VideoCapture:
    """A capture of ``path`` (or of ``stream``, a remote file, see
    :func:`_open_stream`) whose next ``grab()`` returns frame ``first``,
    counted as a decode from the start counts.

    OpenCV's frame seek (``CAP_PROP_POS_FRAMES``) turns the index into a
    timestamp and lands wherever the demuxer puts it: exact for MP4, MKV,
    MOV and AVI (B-frames and long GOPs included), but in an MPEG-TS stream
    it silently lands on a later keyframe. So every seek is verified by
    timestamp: in a constant-rate video frame ``k`` is at ``t0 + k / fps``
    (``t0``: the first frame's time). The capture is put on frame
    ``first - 1`` -- seeking there, or when that overshoots seeking further
    back (16, 64, 256, ... frames) -- and decoded forward until its
    timestamp is that frame's, within half a frame period. When no seek
    verifies (variable frame rate, no frame rate) the frames are counted by
    a decode from the start: slower, still exact.
    """
    cap = _capture(path, stream)
    if first <= 0:
        return cap
    fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
    if fps > 0 and cap.grab():
        period_ms = 1000.0 / fps
        target_ms = cap.get(cv2.CAP_PROP_POS_MSEC) + (first - 1) * period_ms
        tolerance_ms = 0.5 * period_ms
        back = 0
        while first - 1 - back > 0:
            cap.set(cv2.CAP_PROP_POS_FRAMES, first - 1 - back)
            ok = cap.grab()
            t = cap.get(cv2.CAP_PROP_POS_MSEC)
            before = ok and t < target_ms + tolerance_ms  # landed at or before the frame wanted
            while ok and t < target_ms - tolerance_ms:  # decode forward to the frame before ``first``
                ok = cap.grab()
                t = cap.get(cv2.CAP_PROP_POS_MSEC)
            if ok and abs(t - target_ms) <= tolerance_ms:
                return cap
            if before and not ok:
                return cap  # decoded from before it to the end: the video stops before ``first`` (truncated)
            back = max(16, 4 * back)
    cap.release()
    cap = _capture(path, stream)
    for _ in range(first):  # count frames from the start
        if not cap.grab():
            break
    return cap


def _iter_video(spec: SourceSpec, frame_indices: range, expected_end: int | None,
                streams: list | None = None) -> Iterator[StereoFrame | FrameReadError]:
    """Decode ``frame_indices`` of a video (``streams``: the left and right
    files' :class:`~stereo_data_engine.storage.RemoteStream`, or None where
    a file is local). A stream that fails mid-way (the object deleted, the
    network gone) is a :class:`SourceReadError`, not a truncated video."""
    first = frame_indices.start
    streams = streams or [None, None]
    caps = [_open_at(spec.path, first, streams[0])]
    try:
        if spec.kind == "video-pair":
            assert spec.right is not None
            caps.append(_open_at(spec.right, first, streams[1] if len(streams) > 1 else None))
        fps = caps[0].get(cv2.CAP_PROP_FPS) or 0.0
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
                for path, stream in zip((spec.path, spec.right), streams):
                    if stream is not None and stream.error is not None:
                        raise SourceReadError(f"{display_path(path)}: cannot fetch ({stream.error})")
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
                left, right = split_packed(images[0], spec.layout, spec.swap_eyes, from_bgr=True)
            yield StereoFrame(idx, ts, left, right)
    finally:
        for cap in caps:
            cap.release()


# ----------------------------------------------------------------- gates
_GATE_WIDTH = 480  # gates run on a fixed-width grey copy: thresholds do not depend on resolution


def grey_of(image: np.ndarray) -> np.ndarray:
    """uint8 ``(H, W)`` grey of an RGB ``(H, W, 3)`` image (a grey one as it is):
    computed once per frame and handed to the gates and the rectification check."""
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def _gate_grey(image: np.ndarray) -> np.ndarray:
    grey = grey_of(image)
    h, w = grey.shape
    if w > _GATE_WIDTH:
        grey = cv2.resize(grey, (_GATE_WIDTH, max(1, round(h * _GATE_WIDTH / w))), interpolation=cv2.INTER_AREA)
    return grey


def sharpness_score(image: np.ndarray) -> float:
    """Variance of the Laplacian of the grey image at 480 px width: low for
    blurred frames. image: uint8 (H, W, 3) RGB or its grey (H, W)."""
    return float(cv2.Laplacian(_gate_grey(image), cv2.CV_32F).var())


def thumbnail(image: np.ndarray) -> np.ndarray:
    """64×36 float32 grey thumbnail used by the near-duplicate check.
    image: uint8 (H, W, 3) RGB or its grey (H, W)."""
    return cv2.resize(grey_of(image), (64, 36), interpolation=cv2.INTER_AREA).astype(np.float32)


def frame_change(previous_thumb: np.ndarray | None, thumb: np.ndarray) -> float | None:
    """Mean absolute grey-level change between consecutive sampled frames
    (0–255 scale); None for the first frame of a work unit."""
    if previous_thumb is None:
        return None
    return float(np.mean(np.abs(thumb - previous_thumb)))
