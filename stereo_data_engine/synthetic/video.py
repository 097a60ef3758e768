"""Video writing that falls back to another container when this OpenCV cannot write and read back the first."""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

# Video containers tried in order: mp4v is in every opencv-python wheel's
# ffmpeg; MJPG in AVI is OpenCV's own writer, always present.
VIDEO_CANDIDATES = (("clip.mp4", "mp4v"), ("clip.avi", "MJPG"))


class VideoSink:
    """Streams side-by-side frames (uint8 (H, 2W, 3) RGB) into the first
    ``(file name, fourcc)`` candidate that opens, so a clip never sits in
    memory; :meth:`finish` checks the file reads back with the right frame
    count and size and otherwise re-encodes, from ``rerender``, with the next
    candidates (warning that it fell back)."""

    def __init__(self, out: Path, size_wh: tuple[int, int], fps: float,
                 candidates: Sequence[tuple[str, str]] = VIDEO_CANDIDATES):
        self.out, self.size, self.fps = out, size_wh, float(fps)
        self.candidates = list(candidates)
        self.count = 0
        self._next = 0
        self._open_next()

    def _open_next(self) -> None:
        while self._next < len(self.candidates):
            name, fourcc = self.candidates[self._next]
            self._next += 1
            self.path, self.fourcc = self.out / name, fourcc
            self.writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*fourcc), self.fps, self.size)
            if self.writer.isOpened():
                return
            self.writer.release()
            self.path.unlink(missing_ok=True)
        tried = ", ".join(f"{name} ({fourcc})" for name, fourcc in self.candidates)
        raise RuntimeError(f"this OpenCV build could write none of: {tried}")

    def write(self, frame_rgb: np.ndarray) -> None:
        self.writer.write(cv2.cvtColor(frame_rgb, cv2.COLOR_RGB2BGR))
        self.count += 1

    def finish(self, rerender) -> tuple[Path, str]:
        """rerender(i) -> frame i again (only called after a failed check)."""
        expected = (self.count, self.size[1], self.size[0])
        while True:
            self.writer.release()
            if video_shape(self.path) == expected:
                break
            self.path.unlink(missing_ok=True)
            self._open_next()
            for i in range(expected[0]):
                self.writer.write(cv2.cvtColor(rerender(i), cv2.COLOR_RGB2BGR))
        if (self.path.name, self.fourcc) != tuple(self.candidates[0]):
            name0, fourcc0 = self.candidates[0]
            warnings.warn(
                f"could not write {name0} ({fourcc0}) with this OpenCV; wrote {self.path.name} ({self.fourcc}) instead",
                RuntimeWarning,
                stacklevel=3,
            )
        return self.path, self.fourcc


def video_shape(path: Path) -> tuple[int, int, int]:
    """(frames decoded, height, width) of a video; (0, 0, 0) if unreadable."""
    cap = cv2.VideoCapture(str(path))
    count, shape = 0, (0, 0)
    try:
        while True:
            ok, img = cap.read()
            if not ok:
                break
            if count == 0:
                shape = img.shape[:2]
            elif img.shape[:2] != shape:
                return 0, 0, 0
            count += 1
    finally:
        cap.release()
    return count, *shape
