"""Benchmark import: SceneFlow, Middlebury, ETH3D and KITTI read by ``sde eval``'s readers (train/datasets.py) and written as shards.

Each pair of a :mod:`train.datasets` reader becomes one sample
(:func:`~train.shard_import.imported_sample`): the views losslessly as PNG
(``left.png``, ``right.png``; these sets ship PNGs, and Middlebury's downscaled
resolutions are the reader's area-averaged images), the ground truth in
``disp.png`` at ``disp_scale`` steps, ``TEACHER_VALID`` on every labelled pixel
(occluded ones included: they are ground truth too).

Names are a contract (a leakage guard matches them against evaluation sets):
``source = "<family>/<name>"``, ``name`` exactly the reader's
:attr:`~train.datasets.BenchmarkSample.name`, family one of :data:`FAMILIES`.

The camera, honestly:

- Middlebury, ETH3D: ``K`` and the baseline (mm in the file, metres stored) from
  the scene's ``calib.txt`` (``cam0``), ``intrinsics_source: calibration``; at a
  resolution the reader downscales by ``f`` from a finer folder, ``fx, fy`` / f and
  ``c`` → ``(c + 0.5) / f - 0.5`` (pixel centres of the averaged blocks). Their
  ``doffs`` (``cx1 - cx0``: depth = f·B / (d + doffs)) is in ``teacher.params``.
- KITTI: ``K`` and baseline from the calibration release's ``calib/<id>.txt``
  (2012: ``P2``, ``P3``) or ``calib_cam_to_cam/<id>.txt`` (2015: ``P_rect_02``,
  ``P_rect_03``) next to the images when present; otherwise ``K`` from an assumed
  60° field of view (``assumed_fov``: the pairs ship none, and KITTI's focal
  length differs between drives), no baseline.
- SceneFlow: the published virtual camera (``intrinsics_source: published``):
  focal 1050 px (35 mm), Driving's ``15mm_focallength`` scenes 450 px, the
  principal point at the image centre; the baseline is 1 scene unit, not metres
  (``baseline_m: null``).

Non-occluded masks (Middlebury, ETH3D, KITTI's ``noc`` maps) are not a
``mask.png`` bit: the sample format has none meaning "non-occluded" (left-right
consistency, bit 8, is a teacher's check and would drop occluded ground truth
from training). Their share of the labelled pixels is ``teacher.params
["nonocc_fraction"]``; the masks stay with the benchmark readers.
"""

from __future__ import annotations

import functools
import hashlib
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stereo_data_engine.conventions import intrinsics_from_fov, sample_key
from stereo_data_engine.output.codecs import encode_image
from stereo_data_engine.output.sample_format import view_member

from .datasets import (
    BenchmarkDataset,
    DatasetError,
    eth3d,
    kitti,
    middlebury,
    read_middlebury_calib,
    sceneflow,
    sceneflow_focal_px,
    sceneflow_pairs,
)
from .shard_import import Camera, ImportedSample, ImportSource, imported_sample

FAMILIES = ("sceneflow", "middlebury", "eth3d", "kitti2012", "kitti2015")
ASSUMED_FOV_DEG = 60.0
_CAM = re.compile(r"^\[\s*([^;\]]+);([^;\]]+);([^;\]]+)\]$")


def parse_calib_matrix(text: str, where: str) -> np.ndarray:
    """Middlebury/ETH3D ``cam0=[f 0 cx; 0 f cy; 0 0 1]`` -> float64 (3, 3)."""
    m = _CAM.match(text.strip())
    try:
        rows = [[float(v) for v in m.group(i).split()] for i in (1, 2, 3)] if m else []
    except ValueError:
        rows = []
    if len(rows) != 3 or any(len(r) != 3 for r in rows) or not rows[0][0] > 0 or not rows[1][1] > 0:
        raise DatasetError(f"{where}: cam0 must be [fx 0 cx; 0 fy cy; 0 0 1] with fx, fy > 0, got {text!r}")
    return np.array(rows, np.float64)


def downscaled_intrinsics(K: np.ndarray, factor: int) -> np.ndarray:
    """K (3, 3) of an image averaged in ``factor x factor`` blocks: new pixel ``u'``
    covers ``factor·u' … factor·u' + factor - 1``, so ``u = factor·u' + (factor - 1) / 2``."""
    scaled = np.array(K, np.float64)
    scaled[0, 0], scaled[1, 1] = K[0, 0] / factor, K[1, 1] / factor
    scaled[0, 2], scaled[1, 2] = (K[0, 2] + 0.5) / factor - 0.5, (K[1, 2] + 0.5) / factor - 0.5
    return scaled


def _assumed_camera(w: int, h: int) -> Camera:
    return Camera(intrinsics_from_fov(w, h, ASSUMED_FOV_DEG), None, ASSUMED_FOV_DEG, "assumed_fov")


def _calib_camera(calib_file: Path, factor: int, w: int, h: int) -> tuple[Camera, dict]:
    """Middlebury/ETH3D ``calib.txt`` -> the camera at the stored size and the params it adds."""
    calib = read_middlebury_calib(calib_file)
    if "cam0" not in calib or not isinstance(calib["cam0"], str):
        raise DatasetError(f"{calib_file}: no cam0=[...] line")
    for key, size in (("width", w), ("height", h)):
        if isinstance(calib.get(key), float) and int(calib[key]) // factor != size:
            raise DatasetError(f"{calib_file}: {key}={int(calib[key])}, but the image is {size} px"
                               + (f" after downscaling by {factor}" if factor > 1 else ""))
    K = downscaled_intrinsics(parse_calib_matrix(calib["cam0"], str(calib_file)), factor)
    baseline = calib.get("baseline")
    if baseline is not None and not (isinstance(baseline, float) and baseline > 0):
        raise DatasetError(f"{calib_file}: baseline must be a positive number (mm), got {baseline!r}")
    params = {}
    if isinstance(calib.get("doffs"), float):
        params["doffs_px"] = calib["doffs"] / factor
    if isinstance(calib.get("ndisp"), float):
        params["ndisp_px"] = calib["ndisp"] / factor
    return Camera(K, None if baseline is None else baseline / 1000.0, None, "calibration"), params


def _kitti_projections(path: Path, keys: tuple[str, str]) -> tuple[np.ndarray, np.ndarray]:
    """The two (3, 4) projection matrices named ``keys`` of a KITTI calibration file."""
    found = {}
    for line in path.read_text().splitlines():
        key, sep, values = line.partition(":")
        if sep and key.strip() in keys:
            try:
                found[key.strip()] = np.array([float(v) for v in values.split()], np.float64).reshape(3, 4)
            except ValueError:
                raise DatasetError(f"{path}: {key.strip()} must be 12 numbers") from None
    missing = [k for k in keys if k not in found]
    if missing:
        raise DatasetError(f"{path}: no {', '.join(missing)} line")
    return found[keys[0]], found[keys[1]]


_KITTI_CALIB = {2012: ("calib", ("P2", "P3")), 2015: ("calib_cam_to_cam", ("P_rect_02", "P_rect_03"))}


def _kitti_camera(base: Path, year: int, name: str, w: int, h: int) -> tuple[Camera, str | None]:
    folder, keys = _KITTI_CALIB[year]
    path = base / folder / f"{name.split('_')[0]}.txt"
    if not path.is_file():
        return _assumed_camera(w, h), None
    left, right = _kitti_projections(path, keys)
    K = left[:, :3]
    baseline = (left[0, 3] - right[0, 3]) / K[0, 0]  # P[0, 3] = fx · t_x of each rectified camera
    if not K[0, 0] > 0 or not baseline > 0:
        raise DatasetError(f"{path}: {keys[0]}/{keys[1]} give focal {K[0, 0]:g} px, baseline {baseline:g} m")
    return Camera(K, float(baseline), None, "calibration"), str(path)


@functools.lru_cache(maxsize=4)
def _open(family: str, root: str, variant: str | None) -> BenchmarkDataset:
    """The reader of a family (cached: a worker process lists the folder once)."""
    path = Path(root)
    if not path.is_dir():
        raise DatasetError(f"{root}: {'is not a folder' if path.exists() else 'does not exist'} ({family})")
    if family == "middlebury":
        return middlebury(path, variant)
    if family == "eth3d":
        return eth3d(path)
    if family in ("kitti2012", "kitti2015"):
        return kitti(path, int(family[5:]))
    if family == "sceneflow":
        return sceneflow(path, variant)
    raise ValueError(f"unknown benchmark family {family!r} (choose from {', '.join(FAMILIES)})")


@functools.lru_cache(maxsize=2)
def _sceneflow_files(root: str, frames_pass: str) -> dict:
    return sceneflow_pairs(root, frames_pass)


@dataclass(frozen=True)
class BenchmarkSource(ImportSource):
    """One benchmark folder for :func:`~train.shard_import.import_shards`.

    family: one of :data:`FAMILIES`. variant: Middlebury's resolution (F, H, Q)
    or SceneFlow's pass (clean, final); None for the others."""

    family: str
    root: str
    variant: str | None = None

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise ValueError(f"unknown benchmark family {self.family!r} (choose from {', '.join(FAMILIES)})")

    def dataset(self) -> BenchmarkDataset:
        return _open(self.family, self.root, self.variant)

    def items(self) -> list[str]:
        # The import's entry (in the main process): list the folder afresh. Workers
        # then reuse this listing (forked) or make their own once (spawned).
        _open.cache_clear()
        _sceneflow_files.cache_clear()
        return list(self.dataset().names)

    def item_name(self, item: str) -> str:
        return item

    def params(self) -> dict:
        info = self.dataset().info
        if self.family == "middlebury":
            return {"resolution": info["resolution"]}
        if self.family == "sceneflow":
            return {"pass": info["pass"]}
        return {}

    def _ground_truth(self, name: str) -> tuple[Path, dict]:
        """The ground-truth file of ``name`` and the params known from the folder."""
        info = self.dataset().info
        if self.family == "middlebury":
            params = {k: info[k] for k in ("resolution", "source_resolution", "downscale_factor")}
            return Path(info["scenes_root"]) / name / "disp0GT.pfm", params
        if self.family == "eth3d":
            return Path(info["gt_root"]) / name / "disp0GT.pfm", {}
        if self.family == "sceneflow":
            pair = _sceneflow_files(self.root, info["pass"])[name]
            return pair.disparity, {"pass": info["pass"], "baseline": "1 scene unit (not metres)"}
        occ = {2012: "disp_occ", 2015: "disp_occ_0"}[info["year"]]
        return Path(info["base"]) / occ / f"{name}.png", {}

    def _camera(self, name: str, w: int, h: int, params: dict) -> Camera:
        info = self.dataset().info
        if self.family in ("middlebury", "eth3d"):
            scene_root = info["scenes_root"] if self.family == "middlebury" else info["images_root"]
            calib_file = Path(scene_root) / name / "calib.txt"
            if not calib_file.is_file():
                return _assumed_camera(w, h)
            camera, extra = _calib_camera(calib_file, info.get("downscale_factor", 1), w, h)
            params.update(extra)
            return camera
        if self.family == "sceneflow":
            f = sceneflow_focal_px(name)
            return Camera(np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]], np.float64), None, None,
                          "published")
        camera, calib = _kitti_camera(Path(info["base"]), info["year"], name, w, h)
        if calib is not None:
            params["calibration"] = calib
        return camera

    def convert(self, item: str, frame_index: int, disp_scale: float) -> ImportedSample:
        sample = self.dataset().load(item)
        h, w = sample.gt.shape
        gt_file, params = self._ground_truth(item)
        camera = self._camera(item, w, h, params)
        labelled = np.isfinite(sample.gt) & (sample.gt > 0)
        if sample.nonocc is not None:
            params["nonocc_fraction"] = float((sample.nonocc & labelled).sum() / max(int(labelled.sum()), 1))
        teacher = {"spec": self.family, "path": str(gt_file),
                   "content_hash": hashlib.sha256(gt_file.read_bytes()).hexdigest()[:16], "params": params}
        views = {view_member(eye, "png"): encode_image(img, "png")
                 for eye, img in (("left", sample.left), ("right", sample.right))}
        return imported_sample(key=sample_key(f"{self.family}-{item}", frame_index), source=f"{self.family}/{item}",
                               frame_index=frame_index, views=views, disparity=sample.gt, disp_scale=disp_scale,
                               camera=camera, teacher=teacher)
