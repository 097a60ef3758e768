"""FSD import: Fast-FoundationStereo's synthetic set (and its pseudo-label release) decoded from 24-bit RGB disparity PNGs into this project's shards.

The method's synthetic set (FSD, about 1M pairs) and the released Stereo4D
pseudo-labels store disparity as an 8-bit RGB PNG whose three channels are the
digits of a base-255 number of thousandths of a pixel::

    d = (R·255² + G·255 + B) / 1000        (px; R, G, B in the PNG's RGB order)

:func:`decode_rgb24_disparity` reads that code exactly (float64, then float32:
every code up to 255³ is a multiple of 1/1000 that float32 holds to < 1e-3 of
its value, far finer than a shard's step); :func:`encode_rgb24_disparity` is its
inverse (for writing test data). A code of 0 is taken as "no label" (FSD's
invalid pixels; the release's sky is also 0, which this project can only mark as
"no label" without a sky mask — documented, never guessed).

Layout read by :func:`fsd_pairs` (FSD as released)::

    ROOT/<scene>/dataset/data/left/rgb/<id>.jpg
    ROOT/<scene>/dataset/data/right/rgb/<id>.jpg
    ROOT/<scene>/dataset/data/left/disparity/<id>.png

:func:`fsd_sample` turns one pair into a shard sample: the disparity is stored
in ``disp.png`` at ``disp_scale`` steps (1/64 px by default), so a stored
label is within half a step of the decoded value (1/128 px) wherever it fits in
16 bits (``65535 / disp_scale`` px; larger values are "no label" and counted).
The metadata says honestly what is known: the images' size, K from an
*assumed* 60° field of view (``intrinsics_source: assumed_fov``: FSD ships no
intrinsics with the pairs), no baseline, the teacher ``{"kind": "imported",
"spec": "fsd"}`` (ground truth of a renderer, not a model) and no monocular
model (``normal_check: skipped``). :func:`import_fsd` writes the shards through
:mod:`train.shard_import`, the engine every ``sde import`` shares.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from stereo_data_engine.conventions import intrinsics_from_fov, sample_key
from stereo_data_engine.output.sample_format import Sample, view_member

from .shard_import import Camera, ImportedSample, ImportSource, imported_sample, import_shards

RGB24_BASE = 255  # the published code: R·255² + G·255 + B (not 256)
RGB24_UNITS_PER_PX = 1000.0
ASSUMED_FOV_DEG = 60.0


def decode_rgb24_disparity(rgb: np.ndarray) -> np.ndarray:
    """uint8 (H, W, 3) in RGB order -> float32 (H, W) disparity in px, NaN where the code is 0."""
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"a 24-bit disparity must be uint8 (H, W, 3), got {rgb.dtype} {rgb.shape}")
    code = (rgb[..., 0].astype(np.int64) * RGB24_BASE + rgb[..., 1]) * RGB24_BASE + rgb[..., 2]
    disparity = (code / RGB24_UNITS_PER_PX).astype(np.float32)
    disparity[code == 0] = np.nan
    return disparity


def encode_rgb24_disparity(disparity: np.ndarray) -> np.ndarray:
    """float (H, W) px -> uint8 (H, W, 3) RGB code (thousandths rounded; NaN and <= 0 -> 0)."""
    with np.errstate(invalid="ignore"):
        code = np.where(np.isfinite(disparity) & (disparity > 0), np.rint(disparity * RGB24_UNITS_PER_PX), 0)
    code = code.astype(np.int64)
    if code.max(initial=0) >= RGB24_BASE**3:
        raise ValueError(f"disparity above {(RGB24_BASE**3 - 1) / RGB24_UNITS_PER_PX} px cannot be coded")
    r, rest = np.divmod(code, RGB24_BASE**2)
    g, b = np.divmod(rest, RGB24_BASE)
    return np.stack([r, g, b], -1).astype(np.uint8)


def read_rgb24_disparity_png(path: str | Path) -> np.ndarray:
    """A 24-bit RGB disparity PNG -> float32 (H, W) px (NaN: no label)."""
    path = Path(path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{path}: not a readable PNG")
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] not in (3, 4):
        raise ValueError(f"{path}: expected an 8-bit RGB PNG (24-bit disparity code), got {img.dtype} {img.shape}")
    return decode_rgb24_disparity(np.ascontiguousarray(img[..., 2::-1]))  # OpenCV reads BGR(A)


@dataclass(frozen=True)
class FsdPair:
    scene: str
    frame: str
    left: Path
    right: Path
    disparity: Path


def fsd_pairs(root: str | Path) -> list[FsdPair]:
    """Every complete pair under ``root`` (module doc), sorted by scene then frame id:
    the same order on every run (the import is deterministic and resumable by it)."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such FSD folder")
    pairs = []
    for disp in sorted(root.glob("*/dataset/data/left/disparity/*.png")):
        data = disp.parents[2]
        left = data / "left" / "rgb" / f"{disp.stem}.jpg"
        right = data / "right" / "rgb" / f"{disp.stem}.jpg"
        if left.is_file() and right.is_file():
            pairs.append(FsdPair(disp.parents[4].name, disp.stem, left, right, disp))
    if not pairs:
        raise FileNotFoundError(f"{root}: no FSD pairs (<scene>/dataset/data/left/disparity/*.png with "
                                "left/rgb and right/rgb JPEGs)")
    return pairs


def _read_rgb(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{path}: not a readable image")
    return np.ascontiguousarray(img[..., ::-1])


def _fsd_imported(pair: FsdPair, frame_index: int, disp_scale: float) -> ImportedSample:
    left, right = _read_rgb(pair.left), _read_rgb(pair.right)
    disparity = read_rgb24_disparity_png(pair.disparity)
    h, w = disparity.shape
    if left.shape[:2] != (h, w) or right.shape[:2] != (h, w):
        raise ValueError(f"{pair.disparity}: {w}x{h}, but the views are {left.shape[1]}x{left.shape[0]} and "
                         f"{right.shape[1]}x{right.shape[0]}")
    camera = Camera(intrinsics_from_fov(w, h, ASSUMED_FOV_DEG), None, ASSUMED_FOV_DEG, "assumed_fov")
    teacher = {"spec": "fsd", "path": str(pair.disparity),
               "content_hash": hashlib.sha256(pair.disparity.read_bytes()).hexdigest()[:16],
               "params": {"code": "(R*255^2 + G*255 + B) / 1000", "frame": pair.frame}}
    views = {view_member("left", "jpg"): pair.left.read_bytes(), view_member("right", "jpg"): pair.right.read_bytes()}
    return imported_sample(key=sample_key(pair.scene, frame_index), source=f"fsd/{pair.scene}",
                           frame_index=frame_index, views=views, disparity=disparity, disp_scale=disp_scale,
                           camera=camera, teacher=teacher)


def fsd_sample(pair: FsdPair, frame_index: int, disp_scale: float = 64.0) -> tuple[Sample, dict]:
    """One FSD pair as a shard sample (module doc) and counts ``{"labelled", "clipped"}``.

    The views are stored as the released JPEG bytes (no re-encoding); the mask marks
    every labelled pixel ``TEACHER_VALID`` (ground truth needs no consistency check)."""
    imported = _fsd_imported(pair, frame_index, disp_scale)
    return imported.sample, {"labelled": imported.labelled, "clipped": imported.clipped}


@dataclass(frozen=True)
class FsdSource(ImportSource):
    """FSD under ``root`` for :func:`~train.shard_import.import_shards`."""

    root: Path
    family = "fsd"

    def items(self) -> list[FsdPair]:
        return fsd_pairs(self.root)

    def item_name(self, item: FsdPair) -> str:
        return f"{item.scene}/{item.frame}"

    def convert(self, item: FsdPair, frame_index: int, disp_scale: float) -> ImportedSample:
        return _fsd_imported(item, frame_index, disp_scale)


def import_fsd(root: str | Path, out: str | Path, *, per_shard: int = 1000, disp_scale: float = 64.0,
               workers: int = 1, log=lambda _m: None) -> dict:
    """FSD under ``root`` -> ``out/shard-XXXXXX.tar`` (+ frames parquet, stats JSON), like ``curate``'s.

    Deterministic: pairs in :func:`fsd_pairs` order, shard ``i`` holds pairs
    ``i·per_shard …``, frame index = the pair's position. Resumable: a shard whose
    stats file (the writer's done marker) exists is skipped. Parallel: ``workers``
    processes, one shard each at a time (:func:`~train.shard_import.import_shards`).
    Returns counts (pairs, shards written and skipped, labelled and clipped pixels
    of the shards written now)."""
    return import_shards(FsdSource(Path(root)), out, per_shard=per_shard, disp_scale=disp_scale, workers=workers,
                         log=log)
