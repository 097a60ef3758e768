"""Readers of the standard stereo benchmarks, from local folders only.

Every reader yields :class:`BenchmarkSample` (unpacks as ``name, left, right,
gt, nonocc``) following :mod:`stereo_data_engine.conventions`:

- ``left``, ``right``: uint8 ``(H, W, 3)`` RGB (grey images are repeated to 3 channels);
- ``gt``: float32 ``(H, W)`` disparity in px of ``left``, ``NaN`` unknown;
- ``nonocc``: bool ``(H, W)``, True on non-occluded pixels, or None when the
  benchmark has no such mask (then only the "all" region is scored).

Layouts (``DIR`` is what the dataset SPEC names):

- ``middlebury-F|H|Q:DIR`` -- Middlebury 2014 / MiddEval3. Scenes are
  ``<scene>/im0.png, im1.png, disp0GT.pfm`` with optional ``mask0nocc.png``
  (255 = non-occluded) and ``calib.txt`` (its ``ndisp`` becomes the sample's
  search-range hint). ``DIR`` may be the ``MiddEval3`` root (``trainingF/``,
  ``trainingH/``, ``trainingQ/`` inside), one ``training<R>``/``test<R>``
  folder, or a folder of full-resolution scenes. The official folder of the
  requested resolution is used when present; otherwise a finer one (or plain
  full-resolution scenes) is **downscaled** by the factor between them
  (:func:`downscale_ground_truth`: images area-averaged, disparity values
  divided by the factor). ``middlebury:DIR`` takes the resolution from
  ``resolution=``, or from a ``training<R>`` folder name.
- ``eth3d:DIR`` -- ETH3D two-view: ``<scene>/im0.png, im1.png, disp0GT.pfm,
  mask0nocc.png`` in one folder, or the release layout ``two_view_training/``
  + ``two_view_training_gt/`` (``DIR`` the parent of both, or the first one).
- ``kitti2012:DIR`` -- ``colored_0/, colored_1/, disp_occ/`` (+ ``disp_noc/``),
  ``<id>_10.png``; ``kitti2015:DIR`` -- ``image_2/, image_3/, disp_occ_0/``
  (+ ``disp_noc_0/``). ``DIR`` or ``DIR/training``. Disparity is 16-bit PNG /
  256, 0 unknown; ground truth is the ``occ`` map (all pixels with a label),
  the non-occluded mask is where the ``noc`` map has a label.
- ``sceneflow:DIR`` (``sceneflow-final:DIR`` for the final pass) -- SceneFlow
  (FlyingThings3D, Driving, Monkaa) as released: ``frames_cleanpass/<path>/left/<id>.png``
  (or ``frames_finalpass/``), the right view at ``.../right/<id>.png`` and
  ``disparity/<path>/left/<id>.pfm`` under the same sub-path. ``DIR`` holds
  ``frames_<pass>pass/`` and ``disparity/`` itself, or subset folders that do
  (``FlyingThings3D/``, ``Driving/``, ``Monkaa/``). A pair is named
  ``<subset folder>/<path>/<id>`` (e.g. ``FlyingThings3D/TRAIN/A/0000/0006``), the
  same for both passes; there is no non-occluded mask. The camera is the
  published one (:func:`sceneflow_focal_px`).
- ``folder:DIR`` -- ``left/, right/, disparity/`` matched by file stem;
  disparity ``.pfm`` (also ``.npy`` or 16-bit ``.png`` / 256), optional
  ``nonocc/<stem>.png|.npy`` masks (nonzero = non-occluded).

A folder that does not match its layout raises :class:`DatasetError` naming
the folder and what is missing, before any image is read.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np

from stereo_data_engine.mapio import (
    MAP_EXTENSIONS,
    MASK_EXTENSIONS,
    MapFormatError,
    find_map,
    read_kitti_disparity,
    read_map,
    read_mask,
    read_pfm,
)

RESOLUTIONS = {"F": 1, "H": 2, "Q": 4}  # Middlebury: full, half, quarter
SCENEFLOW_PASSES = ("clean", "final")
DATASET_KINDS = ("middlebury", "middlebury-F", "middlebury-H", "middlebury-Q", "eth3d", "kitti2012", "kitti2015",
                 "sceneflow", "sceneflow-clean", "sceneflow-final", "folder")
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".tif", ".tiff")


class DatasetError(ValueError):
    """A dataset SPEC or folder that cannot be read as the benchmark it names.
    The message starts with the folder or file."""


@dataclass(frozen=True, eq=False)
class BenchmarkSample:
    """One evaluation pair. Unpacks as ``name, left, right, gt, nonocc``.

    name: scene or frame id, unique in its dataset (a plain file name; for
        SceneFlow a relative path, ``<subset>/<path>/<id>``).
    left, right: uint8 ``(H, W, 3)`` RGB, rectified.
    gt: float32 ``(H, W)`` left disparity (px of ``left``), ``NaN`` unknown.
    nonocc: bool ``(H, W)`` non-occluded pixels, or None (no mask).
    max_disparity: search-range hint in px of this resolution (Middlebury's
        ``ndisp``), or None.
    """

    name: str
    left: np.ndarray
    right: np.ndarray
    gt: np.ndarray
    nonocc: np.ndarray | None
    max_disparity: float | None = None

    def __iter__(self) -> Iterator:
        return iter((self.name, self.left, self.right, self.gt, self.nonocc))


@dataclass
class BenchmarkDataset:
    """A list of named pairs and how to load each. Load lazily: ``len(ds)``,
    ``ds.names``, ``ds.load(name)``, ``for sample in ds``."""

    kind: str
    root: Path
    names: list[str]
    _loader: Callable[[str], BenchmarkSample] = field(repr=False)
    info: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.names)

    def __iter__(self) -> Iterator[BenchmarkSample]:
        for name in self.names:
            yield self.load(name)

    def load(self, name: str) -> BenchmarkSample:
        if name not in self.names:
            raise KeyError(f"{self.root}: no pair named {name!r} in this {self.kind} dataset")
        sample = self._loader(name)
        _check_sample(sample)
        return sample

    def describe(self) -> dict:
        """JSON-able: kind, root, number of pairs and reader details."""
        return {"kind": self.kind, "root": str(self.root), "n_pairs": len(self.names), **self.info}

    def limit(self, n: int | None) -> "BenchmarkDataset":
        """The first ``n`` pairs (all for None)."""
        if n is None:
            return self
        if n < 1:
            raise ValueError(f"limit must be >= 1, got {n}")
        return BenchmarkDataset(self.kind, self.root, self.names[:n], self._loader, dict(self.info))


# ---------------------------------------------------------------------------
# SPEC


def parse_dataset_spec(spec: str, resolution: str | None = None) -> tuple[str, Path, str | None]:
    """``"middlebury-H:/data/MiddEval3"`` → ``("middlebury", Path, "H")``;
    ``"kitti2015:/d"`` → ``("kitti2015", Path, None)``; ``"sceneflow:/d"`` →
    ``("sceneflow", Path, "clean")`` (``sceneflow-final`` → ``"final"``): the
    third item is the variant, Middlebury's resolution or SceneFlow's pass.

    ``resolution`` (F, H or Q) is for Middlebury only; it must agree with a
    ``middlebury-<R>`` kind when both are given.
    """
    kind, sep, arg = str(spec).partition(":")
    kind = kind.strip()
    lowered = kind.lower()
    known = {k.lower(): k for k in DATASET_KINDS}
    if not sep or not arg:
        raise DatasetError(f"--dataset {spec!r}: expected KIND:DIR with KIND one of {', '.join(DATASET_KINDS)}")
    if lowered not in known:
        raise DatasetError(f"--dataset {spec!r}: unknown kind {kind!r} (choose from {', '.join(DATASET_KINDS)})")
    res = resolution.strip().upper() if resolution is not None else None
    if res is not None and res not in RESOLUTIONS:
        raise DatasetError(f"--resolution {resolution!r}: choose F (full), H (half) or Q (quarter)")
    if lowered.startswith("middlebury-"):
        letter = lowered[-1].upper()
        if res is not None and res != letter:
            raise DatasetError(f"--dataset {spec!r} is resolution {letter} but --resolution is {res}")
        return "middlebury", Path(arg), letter
    if lowered == "middlebury":
        return "middlebury", Path(arg), res
    if res is not None:
        raise DatasetError(f"--resolution {res}: only Middlebury datasets have F/H/Q resolutions (got {kind})")
    if lowered.startswith("sceneflow"):
        return "sceneflow", Path(arg), lowered.partition("-")[2] or "clean"
    return lowered, Path(arg), None


def open_dataset(spec: str, *, resolution: str | None = None) -> BenchmarkDataset:
    """The dataset a SPEC names (``KIND:DIR``), checked against its layout."""
    kind, root, res = parse_dataset_spec(spec, resolution)
    if not root.is_dir():
        raise DatasetError(f"{root}: {'is not a folder' if root.exists() else 'does not exist'} (--dataset {spec})")
    if kind == "middlebury":
        return middlebury(root, res)
    if kind == "eth3d":
        return eth3d(root)
    if kind == "kitti2012":
        return kitti(root, 2012)
    if kind == "kitti2015":
        return kitti(root, 2015)
    if kind == "sceneflow":
        return sceneflow(root, res)
    return folder(root)


# ---------------------------------------------------------------------------
# Middlebury 2014 / MiddEval3

_MIDD_SPLIT = re.compile(r"^(training|test)([FHQ])$")


def middlebury(root: str | os.PathLike, resolution: str | None = None) -> BenchmarkDataset:
    """Middlebury 2014 scenes at resolution F, H or Q (see the module docstring)."""
    root = Path(root)
    res = None if resolution is None else str(resolution).upper()
    if res is not None and res not in RESOLUTIONS:
        raise DatasetError(f"{root}: Middlebury resolution must be F, H or Q, got {resolution!r}")
    split = _MIDD_SPLIT.match(root.name)
    splits = {r: root / f"training{r}" for r in RESOLUTIONS if (root / f"training{r}").is_dir()}
    if split:  # one official folder: its own resolution, downscaled if a lower one is asked for
        scenes_root, source = root, split.group(2)
    elif splits:
        if res is None:
            if len(splits) > 1:
                raise DatasetError(
                    f"{root}: holds {', '.join(sorted(p.name for p in splits.values()))}; say which resolution "
                    "(middlebury-F/H/Q:DIR or --resolution)"
                )
            res = next(iter(splits))
        finer = [r for r in ("F", "H", "Q") if r in splits and RESOLUTIONS[r] <= RESOLUTIONS[res]]
        if not finer:
            raise DatasetError(
                f"{root}: no training{res}/ nor a finer folder to downscale (have {', '.join(p.name for p in splits.values())})"
            )
        source = finer[-1]  # the requested folder, else the closest finer one
        scenes_root = splits[source]
    else:  # plain scenes, taken as full resolution
        scenes_root, source = root, "F"
    res = res or source
    if RESOLUTIONS[res] < RESOLUTIONS[source]:
        raise DatasetError(f"{scenes_root}: resolution {source} cannot be read at the finer resolution {res}")
    factor = RESOLUTIONS[res] // RESOLUTIONS[source]

    names = sorted(p.name for p in scenes_root.iterdir() if p.is_dir() and (p / "im0.png").is_file())
    if not names:
        raise DatasetError(
            f"{scenes_root}: not a Middlebury 2014 folder (no <scene>/im0.png, and no trainingF/, trainingH/ or trainingQ/)"
        )
    _require_files(scenes_root, names, ("im1.png", "disp0GT.pfm"), "Middlebury", hint=" (a test split has no ground truth)")

    def load(name: str) -> BenchmarkSample:
        d = scenes_root / name
        left, right = read_image(d / "im0.png"), read_image(d / "im1.png")
        gt = _read_gt_pfm(d / "disp0GT.pfm", left.shape)
        mask_file = d / "mask0nocc.png"
        nonocc = read_nonocc_png(mask_file, left.shape) if mask_file.is_file() else None
        calib = read_middlebury_calib(d / "calib.txt") if (d / "calib.txt").is_file() else {}
        ndisp = calib.get("ndisp")
        if factor > 1:
            left, right = downscale_image(left, factor), downscale_image(right, factor)
            gt, nonocc = downscale_ground_truth(gt, nonocc, factor)
        hint = float(ndisp) / factor if ndisp else None
        return BenchmarkSample(name, left, right, gt, nonocc, hint)

    info = {"resolution": res, "source_resolution": source, "downscale_factor": factor, "scenes_root": str(scenes_root)}
    return BenchmarkDataset(f"middlebury-{res}", root, names, load, info)


def read_middlebury_calib(path: str | os.PathLike) -> dict[str, float | str]:
    """``calib.txt`` (``key=value`` lines; ``cam0=[...]`` kept as text) → dict;
    numbers (``ndisp``, ``baseline``, ``doffs``, ``width``, ...) as float."""
    path = Path(path)
    out: dict[str, float | str] = {}
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: unreadable calib.txt ({exc})") from None
    for i, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line:
            continue
        key, sep, value = line.partition("=")
        if not sep or not key.strip():
            raise DatasetError(f"{path}:{i}: expected key=value, got {line!r}")
        value = value.strip()
        try:
            out[key.strip()] = float(value)
        except ValueError:
            out[key.strip()] = value
    if "ndisp" in out and not (isinstance(out["ndisp"], float) and out["ndisp"] > 0):
        raise DatasetError(f"{path}: ndisp must be a positive number, got {out['ndisp']!r}")
    return out


def downscale_image(image: np.ndarray, factor: int) -> np.ndarray:
    """uint8 ``(H, W, 3)`` → ``(H // f, W // f, 3)`` by area averaging (the
    bottom/right ``H % f``, ``W % f`` rows/columns are dropped first)."""
    if factor == 1:
        return image
    h, w = (image.shape[0] // factor) * factor, (image.shape[1] // factor) * factor
    return cv2.resize(image[:h, :w], (w // factor, h // factor), interpolation=cv2.INTER_AREA)


def downscale_ground_truth(
    gt: np.ndarray, nonocc: np.ndarray | None, factor: int
) -> tuple[np.ndarray, np.ndarray | None]:
    """Ground truth of a full-resolution scene at ``1/factor`` resolution.

    Each ``factor × factor`` block becomes one pixel: disparity = block mean
    ``/ factor`` (disparity is in pixels of its own image); the pixel is unknown
    (``NaN``) unless all of the block is known and its disparities span at most
    ``factor`` px (1 px at the new resolution) -- a block across a depth
    discontinuity has no single true disparity. Non-occluded only if the whole
    block is. Bottom/right remainders are dropped as in :func:`downscale_image`.

    Returns float32 ``(H // f, W // f)`` and bool ``(H // f, W // f)`` or None.
    """
    if factor == 1:
        return gt, nonocc
    h, w = (gt.shape[0] // factor) * factor, (gt.shape[1] // factor) * factor
    blocks = gt[:h, :w].astype(np.float64).reshape(h // factor, factor, w // factor, factor)
    known = np.isfinite(blocks).all(axis=(1, 3))
    safe = np.where(np.isfinite(blocks), blocks, 0.0)  # unknown blocks are discarded below
    mean = safe.mean(axis=(1, 3))
    span = safe.max(axis=(1, 3)) - safe.min(axis=(1, 3))
    ok = known & (span <= factor)
    out = np.where(ok, mean / factor, np.nan).astype(np.float32)
    small_mask = None
    if nonocc is not None:
        small_mask = nonocc[:h, :w].reshape(h // factor, factor, w // factor, factor).all(axis=(1, 3)) & ok
    return out, small_mask


# ---------------------------------------------------------------------------
# ETH3D two-view


def eth3d(root: str | os.PathLike) -> BenchmarkDataset:
    """ETH3D two-view training scenes (see the module docstring)."""
    root = Path(root)
    if (root / "two_view_training").is_dir():
        images_root, gt_root = root / "two_view_training", root / "two_view_training_gt"
    elif root.name == "two_view_training" and (root.parent / "two_view_training_gt").is_dir():
        images_root, gt_root = root, root.parent / "two_view_training_gt"
    else:
        images_root = gt_root = root
    names = sorted(p.name for p in images_root.iterdir() if p.is_dir() and (p / "im0.png").is_file())
    if not names:
        raise DatasetError(f"{root}: not an ETH3D two-view folder (no <scene>/im0.png and no two_view_training/)")
    if not gt_root.is_dir():
        raise DatasetError(f"{root}: not an ETH3D two-view folder ({gt_root.name}/ with the ground truth is missing)")
    _require_files(images_root, names, ("im1.png",), "ETH3D")
    _require_files(gt_root, names, ("disp0GT.pfm",), "ETH3D", hint=" (a test split has no ground truth)")

    def load(name: str) -> BenchmarkSample:
        left, right = read_image(images_root / name / "im0.png"), read_image(images_root / name / "im1.png")
        gt = _read_gt_pfm(gt_root / name / "disp0GT.pfm", left.shape)
        mask_file = gt_root / name / "mask0nocc.png"
        nonocc = read_nonocc_png(mask_file, left.shape) if mask_file.is_file() else None
        return BenchmarkSample(name, left, right, gt, nonocc)

    return BenchmarkDataset("eth3d", root, names, load, {"images_root": str(images_root), "gt_root": str(gt_root)})


# ---------------------------------------------------------------------------
# KITTI 2012 / 2015

_KITTI_LAYOUT = {
    2012: ("colored_0", "colored_1", "disp_occ", "disp_noc"),
    2015: ("image_2", "image_3", "disp_occ_0", "disp_noc_0"),
}


def kitti(root: str | os.PathLike, year: int) -> BenchmarkDataset:
    """KITTI 2012 or 2015 training pairs ``<id>_10`` with ground truth."""
    if year not in _KITTI_LAYOUT:
        raise ValueError(f"KITTI year must be 2012 or 2015, got {year!r}")
    root = Path(root)
    left_dir, right_dir, occ_dir, noc_dir = _KITTI_LAYOUT[year]
    base = root
    if not (base / left_dir).is_dir() and (root / "training" / left_dir).is_dir():
        base = root / "training"
    for sub in (left_dir, right_dir):
        if not (base / sub).is_dir():
            raise DatasetError(f"{root}: not a KITTI {year} folder (no {sub}/)")
    if not (base / occ_dir).is_dir():
        raise DatasetError(f"{root}: not a KITTI {year} training folder (no {occ_dir}/; the testing split has no ground truth)")
    names = sorted(p.stem for p in (base / occ_dir).glob("*_10.png"))
    if not names:
        raise DatasetError(f"{base / occ_dir}: no <id>_10.png disparity maps")
    _require_files(base, [left_dir, right_dir], tuple(f"{n}.png" for n in names), f"KITTI {year}")
    has_noc = (base / noc_dir).is_dir()

    def load(name: str) -> BenchmarkSample:
        left, right = read_image(base / left_dir / f"{name}.png"), read_image(base / right_dir / f"{name}.png")
        gt = read_kitti_disparity(base / occ_dir / f"{name}.png")
        _check_shape(base / occ_dir / f"{name}.png", gt, left.shape)
        nonocc = None
        noc_file = base / noc_dir / f"{name}.png"
        if has_noc and noc_file.is_file():
            noc = read_kitti_disparity(noc_file)
            _check_shape(noc_file, noc, left.shape)
            nonocc = np.isfinite(noc) & np.isfinite(gt)
        return BenchmarkSample(name, left, right, gt, nonocc)

    info = {"year": year, "base": str(base), "nonocc": noc_dir if has_noc else None}
    return BenchmarkDataset(f"kitti{year}", root, names, load, info)


# ---------------------------------------------------------------------------
# SceneFlow (FlyingThings3D, Driving, Monkaa)

# The published virtual camera: a 35 mm lens is 1050 px at 960x540; Driving's
# "15mm_focallength" scenes are 450 px. Principal point at the image centre.
SCENEFLOW_FOCAL_PX = 1050.0
SCENEFLOW_FOCAL_15MM_PX = 450.0


def sceneflow_focal_px(name: str) -> float:
    """The published focal length (px) of a SceneFlow pair, from its name (:func:`sceneflow`)."""
    return SCENEFLOW_FOCAL_15MM_PX if "15mm_focallength" in name.split("/") else SCENEFLOW_FOCAL_PX


@dataclass(frozen=True)
class SceneFlowPair:
    """The files of one SceneFlow pair: left and right views, the left disparity PFM."""

    left: Path
    right: Path
    disparity: Path


def sceneflow_pairs(root: str | os.PathLike, frames_pass: str = "clean") -> dict[str, SceneFlowPair]:
    """Every pair under ``root`` (module docstring) by name, in sorted name order;
    :class:`DatasetError` for a folder that is not SceneFlow or misses a file."""
    root = Path(root)
    if frames_pass not in SCENEFLOW_PASSES:
        raise DatasetError(f"{root}: SceneFlow pass must be clean or final, got {frames_pass!r}")
    if not root.is_dir():
        raise DatasetError(f"{root}: {'is not a folder' if root.exists() else 'does not exist'} (SceneFlow)")
    frames = f"frames_{frames_pass}pass"
    children = sorted(p for p in root.iterdir() if p.is_dir())
    subsets = [root] if (root / frames).is_dir() else [p for p in children if (p / frames).is_dir()]
    if not subsets:
        other = f"frames_{'final' if frames_pass == 'clean' else 'clean'}pass"
        has_other = any((p / other).is_dir() for p in (root, *children))
        hint = f" (it has {other}/: choose that pass)" if has_other else ""
        raise DatasetError(f"{root}: not a SceneFlow folder (no {frames}/ with disparity/ here nor in a subset folder "
                           f"such as FlyingThings3D/){hint}")
    pairs: dict[str, SceneFlowPair] = {}
    missing: list[str] = []
    for subset in subsets:
        if not (subset / "disparity").is_dir():
            raise DatasetError(f"{subset}: a SceneFlow {frames}/ without its disparity/ folder")
        subset_name = subset.resolve().name
        for left in sorted((subset / frames).rglob("left/*.png")):
            rel = left.relative_to(subset / frames)  # <path>/left/<id>.png
            right = left.parent.parent / "right" / left.name
            disparity = subset / "disparity" / rel.with_suffix(".pfm")
            missing += [str(p.relative_to(root)) for p in (right, disparity) if not p.is_file()]
            pairs["/".join((subset_name, *rel.parts[:-2], left.stem))] = SceneFlowPair(left, right, disparity)
    if not pairs:
        raise DatasetError(f"{root}: no SceneFlow pairs ({frames}/<path>/left/<id>.png)")
    if missing:
        raise DatasetError(f"{root}: not a complete SceneFlow folder: missing {_few(missing)}")
    return dict(sorted(pairs.items()))


def sceneflow(root: str | os.PathLike, frames_pass: str | None = "clean") -> BenchmarkDataset:
    """SceneFlow pairs of the clean or final pass (see the module docstring); no non-occluded mask."""
    frames_pass = frames_pass or "clean"
    pairs = sceneflow_pairs(root, frames_pass)

    def load(name: str) -> BenchmarkSample:
        pair = pairs[name]
        left, right = read_image(pair.left), read_image(pair.right)
        return BenchmarkSample(name, left, right, _read_gt_pfm(pair.disparity, left.shape), None)

    return BenchmarkDataset(f"sceneflow-{frames_pass}", Path(root), list(pairs), load, {"pass": frames_pass})


# ---------------------------------------------------------------------------
# Generic folder


def folder(root: str | os.PathLike) -> BenchmarkDataset:
    """``left/, right/, disparity/`` (+ optional ``nonocc/``) matched by file stem."""
    root = Path(root)
    for sub in ("left", "right", "disparity"):
        if not (root / sub).is_dir():
            raise DatasetError(f"{root}: not a stereo folder (no {sub}/; expected left/, right/, disparity/)")
    lefts = {p.stem: p for p in sorted((root / "left").iterdir()) if p.suffix.lower() in IMAGE_EXTENSIONS}
    if not lefts:
        raise DatasetError(f"{root / 'left'}: no images ({', '.join(IMAGE_EXTENSIONS)})")
    rights = {p.stem: p for p in sorted((root / "right").iterdir()) if p.suffix.lower() in IMAGE_EXTENSIONS}
    missing_right = sorted(set(lefts) - set(rights))
    if missing_right:
        raise DatasetError(f"{root / 'right'}: no right image for {_few(missing_right)}")
    try:
        gts = {s: find_map(root / "disparity", [s], extensions=MAP_EXTENSIONS) for s in lefts}
    except ValueError as exc:  # a stem that is not a plain file name
        raise DatasetError(f"{root}: {exc}") from None
    missing_gt = sorted(s for s, p in gts.items() if p is None)
    if missing_gt:
        raise DatasetError(f"{root / 'disparity'}: no disparity map (.pfm, .npy or .png) for {_few(missing_gt)}")
    mask_dir = root / "nonocc"

    def load(name: str) -> BenchmarkSample:
        left, right = read_image(lefts[name]), read_image(rights[name])
        try:
            gt = read_map(gts[name])
        except MapFormatError as exc:
            raise DatasetError(str(exc)) from None
        _check_shape(gts[name], gt, left.shape)
        nonocc = None
        if mask_dir.is_dir():
            mask_file = find_map(mask_dir, [name], extensions=MASK_EXTENSIONS)
            if mask_file is not None:
                try:
                    nonocc = read_mask(mask_file)
                except MapFormatError as exc:
                    raise DatasetError(str(exc)) from None
                _check_shape(mask_file, nonocc, left.shape)
        return BenchmarkSample(name, left, right, gt, nonocc)

    return BenchmarkDataset("folder", root, sorted(lefts), load, {"nonocc_masks": mask_dir.is_dir()})


# ---------------------------------------------------------------------------
# file helpers


def _decode(path: Path, flags: int, what: str) -> np.ndarray:
    """``cv2.imdecode`` of a file's bytes (so "missing" and "corrupt" are told apart)."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise DatasetError(f"{path}: no such file") from None
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    if img is None:
        raise DatasetError(f"{path}: not a decodable {what} (truncated or corrupt?)")
    return img


def read_image(path: str | os.PathLike) -> np.ndarray:
    """An 8-bit image file → uint8 ``(H, W, 3)`` RGB (grey repeated, alpha dropped,
    16-bit scaled to 8 bits by OpenCV)."""
    img = _decode(Path(path), cv2.IMREAD_COLOR, "image")
    return np.ascontiguousarray(img[:, :, ::-1])


def read_nonocc_png(path: str | os.PathLike, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """Middlebury/ETH3D ``mask0nocc.png`` → bool ``(H, W)``: True where the
    8-bit value is 255 (non-occluded); 128 (occluded) and 0 (no ground truth)
    are False. (:func:`stereo_data_engine.mapio.read_mask` maps *nonzero* to
    True, which would count occluded pixels as non-occluded.)"""
    path = Path(path)
    img = _decode(path, cv2.IMREAD_UNCHANGED, "PNG")
    if img.dtype != np.uint8:
        raise DatasetError(f"{path}: expected an 8-bit mask (255 = non-occluded), got {img.dtype}")
    if img.ndim == 3:
        img = img[:, :, 0]
    mask = img == 255
    if shape is not None:
        _check_shape(path, mask, shape)
    return mask


def _read_gt_pfm(path: Path, shape: tuple[int, ...]) -> np.ndarray:
    try:
        raw = read_pfm(path)
    except MapFormatError as exc:
        raise DatasetError(str(exc)) from None
    if raw.ndim != 2:
        raise DatasetError(f"{path}: expected a 1-channel (Pf) disparity PFM, got shape {raw.shape}")
    gt = np.array(raw, dtype=np.float32)
    gt[~np.isfinite(gt)] = np.nan  # inf = unknown (Middlebury, ETH3D)
    _check_shape(path, gt, shape)
    return gt


def _check_shape(path: Path, array: np.ndarray, image_shape: tuple[int, ...]) -> None:
    if array.shape[:2] != tuple(image_shape[:2]):
        (ah, aw), (ih, iw) = array.shape[:2], image_shape[:2]
        raise DatasetError(f"{path}: map is {aw}x{ah} (WxH) but the left image is {iw}x{ih}")


def _check_sample(s: BenchmarkSample) -> None:
    if s.left.shape != s.right.shape:
        raise DatasetError(f"{s.name}: left {s.left.shape} and right {s.right.shape} images differ in size")


def _require_files(root: Path, names: list[str], files: tuple[str, ...], what: str, hint: str = "") -> None:
    """Every ``root/<name>/<file>`` exists, else one error listing the first few missing."""
    missing = [f"{n}/{f}" for n in names for f in files if not (root / n / f).is_file()]
    if missing:
        raise DatasetError(f"{root}: not a complete {what} folder: missing {_few(missing)}{hint}")


def _few(items: list[str], n: int = 5) -> str:
    return ", ".join(items[:n]) + (f" (+{len(items) - n} more)" if len(items) > n else "")


__all__ = [
    "DATASET_KINDS",
    "RESOLUTIONS",
    "BenchmarkDataset",
    "BenchmarkSample",
    "DatasetError",
    "downscale_ground_truth",
    "downscale_image",
    "eth3d",
    "folder",
    "kitti",
    "middlebury",
    "open_dataset",
    "parse_dataset_spec",
    "read_image",
    "read_middlebury_calib",
    "read_nonocc_png",
    "sceneflow",
    "sceneflow_focal_px",
    "sceneflow_pairs",
]
