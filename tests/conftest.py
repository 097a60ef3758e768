"""Shared fixtures: small stereo inputs generated on the fly (no downloads)."""

from __future__ import annotations

import socket
from pathlib import Path

import cv2
import numpy as np
import pytest


def textured_pair(h: int, w: int, disparity: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A fronto-parallel textured plane: right = left shifted by ``disparity`` px.
    Returns uint8 (h, w, 3) RGB left and right."""
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, size=(h // 4 + 1, (w + disparity) // 4 + 2, 3), dtype=np.uint8)
    tex = cv2.resize(base, ((w + disparity) // 4 * 4 + 8, h // 4 * 4 + 4), interpolation=cv2.INTER_CUBIC)[:h]
    # Left pixel x shows texel x; right pixel x' shows texel x' + d, so the
    # same texel sits at x_left - x_right = d (the project's sign convention).
    left = np.ascontiguousarray(tex[:, :w])
    right = np.ascontiguousarray(tex[:, disparity : disparity + w])
    return left, right


def write_sbs_video(path: Path, frames: list[tuple[np.ndarray, np.ndarray]], fps: float = 10.0, layout: str = "sbs") -> Path:
    """Write (left, right) RGB pairs as a packed video with OpenCV (MJPG avi: always available)."""
    left0 = frames[0][0]
    h, w = left0.shape[:2]
    size = {"sbs": (2 * w, h), "tb": (w, 2 * h), "sbs-half": (w, h), "tb-half": (w, h)}[layout]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    assert writer.isOpened()
    for left, right in frames:
        if layout == "sbs":
            packed = np.hstack([left, right])
        elif layout == "tb":
            packed = np.vstack([left, right])
        elif layout == "sbs-half":
            packed = np.hstack([cv2.resize(left, (w // 2, h)), cv2.resize(right, (w // 2, h))])
        else:
            packed = np.vstack([cv2.resize(left, (w, h // 2)), cv2.resize(right, (w, h // 2))])
        writer.write(cv2.cvtColor(packed, cv2.COLOR_RGB2BGR))
    writer.release()
    return path


@pytest.fixture
def moving_plane_video(tmp_path: Path) -> Path:
    """12 frames of a textured plane at 8 px disparity, 96x128 per eye, the
    texture moving 3 px per frame (so no frame is a duplicate)."""
    frames = []
    for i in range(12):
        left, right = textured_pair(96, 200, 8, seed=1)
        frames.append((np.ascontiguousarray(left[:, i * 3 : i * 3 + 128]), np.ascontiguousarray(right[:, i * 3 : i * 3 + 128])))
    return write_sbs_video(tmp_path / "plane.avi", frames)


def _refuse_connection(*args, **kwargs):
    raise OSError("a test tried to open a network connection")


@pytest.fixture(scope="module")
def offline():
    """Hub libraries offline and every socket connection refused, for the
    tests of model loaders (which must never download anything)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("HF_HUB_OFFLINE", "1")
        mp.setenv("TRANSFORMERS_OFFLINE", "1")
        mp.setattr(socket.socket, "connect", _refuse_connection)
        yield
