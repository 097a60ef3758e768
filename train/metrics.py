"""Disparity error metrics: the one definition used by evaluation, benchmarks and reports.

Every metric compares a predicted disparity with the ground truth over a set of
*evaluated pixels*, in pixels of the image both belong to:

- evaluated pixels: ground truth finite (``NaN``/``inf`` = unknown, the
  :mod:`stereo_data_engine.conventions` rule) and inside the given region mask
  (``None`` = every pixel with ground truth, "all"; a non-occluded mask gives
  "nonocc", the benchmarks' headline region);
- absolute error ``e = |pred - gt|`` in px;
- ``epe_px``: mean of ``e`` (end-point error), in **px**;
- ``bad_pixel_pct(X)`` (BP-X): share of evaluated pixels with ``e > X`` px,
  in **percent** (0-100), for X in :data:`BAD_PIXEL_THRESHOLDS_PX`;
- ``d1_pct`` (KITTI's D1): share of evaluated pixels with ``e > 3`` px **and**
  ``e > 5 %`` of ``|gt|`` (both strict, as the KITTI devkit), in **percent**.

Missing predictions (``NaN``/``inf``) are filled before scoring, after the
KITTI devkit's background interpolation of sparse submissions
(:func:`fill_missing_background`: along each row the farther, i.e. *smaller*
disparity of the two nearest valid neighbours, extrapolated at the borders),
and the share of evaluated pixels that was predicted is reported as
``density_pct``. Dense models are unaffected; a sparse baseline such as SGBM
is scored on the filled map, never on its confident subset only.

Averaging over a set of images is stated in every aggregate name:

- ``*_pixel_mean``: pixel-weighted, every evaluated pixel of the set counts
  once (KITTI's convention) -- computed from exact per-image counts and sums,
  not from rounded per-image percentages;
- ``*_image_mean``: image-averaged, each image's value counts once
  (Middlebury/ETH3D tables).

An image with no evaluated pixel has no defined metric: its per-image values
are ``None`` (``null`` in parquet/JSON), it is counted in ``n_images_empty``,
contributes nothing to either mean, and never turns an aggregate into ``NaN``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Mapping, Sequence

import numpy as np

BAD_PIXEL_THRESHOLDS_PX: tuple[float, ...] = (0.5, 1.0, 2.0, 3.0, 4.0)
D1_ABS_THRESHOLD_PX = 3.0
D1_REL_THRESHOLD = 0.05  # fraction of |gt|
REGIONS = ("nonocc", "all")

# What every reported number means; written into evaluation JSON next to the numbers.
METRIC_DEFINITIONS: dict[str, str] = {
    "epe_px": "end-point error: mean |pred - gt| over the evaluated pixels, in px",
    "bp<X>_pct": "BP-X: percent (0-100) of evaluated pixels with |pred - gt| > X px",
    "d1_pct": "D1 (KITTI): percent (0-100) of evaluated pixels with error > 3 px and > 5% of |gt|",
    "density_pct": "percent (0-100) of evaluated pixels the model predicted (the rest were filled before scoring)",
    "*_pixel_mean": "pixel-weighted over the set: every evaluated pixel counts once",
    "*_image_mean": "image-averaged over the set: the mean of per-image values, images without evaluated pixels excluded",
    "region nonocc": "pixels with ground truth inside the benchmark's non-occluded mask",
    "region all": "every pixel with ground truth",
    "missing predictions": "NaN/inf predictions are filled by KITTI-style background interpolation before scoring",
}


def bp_name(thresh_px: float) -> str:
    """Column name of BP-X: ``bp0_5_pct`` for 0.5 px, ``bp2_pct`` for 2 px (dot-free,
    so names stay usable as parquet columns and attribute names)."""
    text = f"{float(thresh_px):g}"
    if "e" in text:
        raise ValueError(f"bad-pixel threshold {thresh_px!r} px has no short name")
    return "bp" + text.replace(".", "_") + "_pct"


# ---------------------------------------------------------------------------
# Pixel-level definitions


def _as_maps(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    pred = np.asarray(pred)
    gt = np.asarray(gt)
    if gt.ndim != 2:
        raise ValueError(f"ground truth must be an (H, W) disparity map, got shape {gt.shape}")
    if pred.shape != gt.shape:
        raise ValueError(f"prediction {pred.shape} and ground truth {gt.shape} differ in shape")
    if mask is not None:
        mask = np.asarray(mask)
        if mask.dtype != np.bool_:
            raise ValueError(f"mask must be bool, got {mask.dtype}")
        if mask.shape != gt.shape:
            raise ValueError(f"mask {mask.shape} and ground truth {gt.shape} differ in shape")
    return pred, gt, mask


def evaluated_pixels(gt: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """bool ``(H, W)``: ground truth finite and, when given, ``mask`` True."""
    gt = np.asarray(gt)
    valid = np.isfinite(gt)
    if mask is not None:
        if mask.shape != gt.shape:
            raise ValueError(f"mask {mask.shape} and ground truth {gt.shape} differ in shape")
        valid &= np.asarray(mask, dtype=bool)
    return valid


def fill_missing_background(pred: np.ndarray) -> np.ndarray:
    """Fill non-finite entries of a float ``(H, W)`` disparity (the KITTI devkit's
    background interpolation); returns a new float32 array.

    Along each row, a run of missing pixels with valid pixels on both sides takes
    the smaller (farther, "background") of those two disparities; a run touching
    the left or right border takes its one neighbour. Rows with no valid pixel
    are then filled column-wise from the nearest valid pixel above or below. A
    map with no valid pixel at all becomes 0 everywhere.
    """
    d = np.array(pred, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"disparity must be (H, W), got shape {d.shape}")
    valid = np.isfinite(d)
    if valid.all():
        return d
    if not valid.any():
        return np.zeros_like(d)
    h, w = d.shape
    cols = np.arange(w)
    for y in np.flatnonzero(valid.any(axis=1) & ~valid.all(axis=1)):
        v = valid[y]
        # nearest valid column at or before / at or after each column
        prev = np.maximum.accumulate(np.where(v, cols, -1))
        nxt = np.minimum.accumulate(np.where(v, cols, w)[::-1])[::-1]
        left = np.where(prev >= 0, d[y, np.clip(prev, 0, w - 1)], np.nan)
        right = np.where(nxt < w, d[y, np.clip(nxt, 0, w - 1)], np.nan)
        fill = np.fmin(left, right)  # fmin: a NaN side (border) yields the other side
        row = d[y]
        row[~v] = fill[~v]
    # Rows without any valid pixel: nearest filled row (rows are now all-or-nothing).
    row_ok = np.isfinite(d).all(axis=1)
    if not row_ok.all():
        rows = np.arange(h)
        prev = np.maximum.accumulate(np.where(row_ok, rows, -1))
        nxt = np.minimum.accumulate(np.where(row_ok, rows, h)[::-1])[::-1]
        for y in np.flatnonzero(~row_ok):
            # the closer of the two, preferring above on ties; one of them exists
            up, down = prev[y], nxt[y]
            src = up if (up >= 0 and (down >= h or y - up <= down - y)) else down
            d[y] = d[src]
    return d


@dataclass(frozen=True)
class ErrorCounts:
    """Exact error tallies of one image over one region; all metrics derive from them.

    n_px: evaluated pixels (ground truth known, inside the region).
    n_predicted: of those, pixels the model predicted (finite before filling).
    abs_error_sum_px: sum of ``|pred - gt|`` over evaluated pixels (px).
    n_bad: per threshold of ``thresholds_px``, pixels with error > threshold.
    n_d1: pixels with error > 3 px and > 5 % of ``|gt|``.
    """

    n_px: int
    n_predicted: int
    abs_error_sum_px: float
    thresholds_px: tuple[float, ...]
    n_bad: tuple[int, ...]
    n_d1: int

    @property
    def empty(self) -> bool:
        return self.n_px == 0

    @property
    def epe_px(self) -> float | None:
        """Mean absolute error over the evaluated pixels (px); None when there are none."""
        return None if self.empty else self.abs_error_sum_px / self.n_px

    def bad_pixel_pct(self, thresh_px: float) -> float | None:
        """% (0-100) of evaluated pixels with error > ``thresh_px`` px; None when there are none."""
        try:
            i = self.thresholds_px.index(float(thresh_px))
        except ValueError:
            raise KeyError(f"BP-{thresh_px:g} was not counted (thresholds: {self.thresholds_px})") from None
        return None if self.empty else 100.0 * self.n_bad[i] / self.n_px

    @property
    def d1_pct(self) -> float | None:
        """% (0-100) of evaluated pixels with error > 3 px and > 5 % of |gt|; None when there are none."""
        return None if self.empty else 100.0 * self.n_d1 / self.n_px

    @property
    def density_pct(self) -> float | None:
        """% (0-100) of evaluated pixels the model predicted before filling; None when there are none."""
        return None if self.empty else 100.0 * self.n_predicted / self.n_px

    def metrics(self) -> dict[str, float | None]:
        """``{"epe_px", "bp<X>_pct"..., "d1_pct", "density_pct"}`` of this image (None when empty)."""
        out: dict[str, float | None] = {"epe_px": self.epe_px}
        for t in self.thresholds_px:
            out[bp_name(t)] = self.bad_pixel_pct(t)
        out["d1_pct"] = self.d1_pct
        out["density_pct"] = self.density_pct
        return out


def error_counts(
    pred: np.ndarray,
    gt: np.ndarray,
    mask: np.ndarray | None = None,
    thresholds_px: Sequence[float] = BAD_PIXEL_THRESHOLDS_PX,
) -> ErrorCounts:
    """Tally the errors of one image.

    Args:
        pred: float ``(H, W)`` predicted disparity (px); ``NaN``/``inf`` = not
            predicted, filled by :func:`fill_missing_background` first.
        gt: float ``(H, W)`` ground-truth disparity (px); non-finite = unknown.
        mask: optional bool ``(H, W)`` region (e.g. non-occluded); None = all
            pixels with ground truth.
        thresholds_px: BP-X thresholds (px, > 0).
    """
    pred, gt, mask = _as_maps(pred, gt, mask)
    thresholds = tuple(float(t) for t in thresholds_px)
    if any(not (t > 0 and math.isfinite(t)) for t in thresholds):
        raise ValueError(f"bad-pixel thresholds must be finite and > 0 px, got {thresholds_px}")
    valid = evaluated_pixels(gt, mask)
    n_px = int(valid.sum())
    if n_px == 0:
        return ErrorCounts(0, 0, 0.0, thresholds, tuple(0 for _ in thresholds), 0)
    predicted = np.isfinite(pred)
    n_predicted = int((predicted & valid).sum())
    filled = pred if predicted.all() else fill_missing_background(pred)
    g = gt[valid].astype(np.float64)
    err = np.abs(filled[valid].astype(np.float64) - g)
    d1 = (err > D1_ABS_THRESHOLD_PX) & (err > D1_REL_THRESHOLD * np.abs(g))
    return ErrorCounts(
        n_px=n_px,
        n_predicted=n_predicted,
        abs_error_sum_px=float(err.sum()),
        thresholds_px=thresholds,
        n_bad=tuple(int((err > t).sum()) for t in thresholds),
        n_d1=int(d1.sum()),
    )


def epe_px(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> float | None:
    """End-point error of one image: mean ``|pred - gt|`` (px) over the evaluated
    pixels; None when there are none. Arrays as in :func:`error_counts`."""
    return error_counts(pred, gt, mask, ()).epe_px


def bad_pixel_pct(pred: np.ndarray, gt: np.ndarray, thresh_px: float, mask: np.ndarray | None = None) -> float | None:
    """BP-X of one image: % (0-100) of evaluated pixels with ``|pred - gt| > thresh_px``
    px; None when there are none. Arrays as in :func:`error_counts`."""
    return error_counts(pred, gt, mask, (thresh_px,)).bad_pixel_pct(thresh_px)


def d1_pct(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> float | None:
    """D1 of one image: % (0-100) of evaluated pixels with error > 3 px and > 5 % of
    ``|gt|``; None when there are none. Arrays as in :func:`error_counts`."""
    return error_counts(pred, gt, mask, ()).d1_pct


# ---------------------------------------------------------------------------
# Set aggregates


def metric_names(thresholds_px: Sequence[float] = BAD_PIXEL_THRESHOLDS_PX) -> list[str]:
    """Per-image metric names in table order: ``epe_px``, ``bp<X>_pct``..., ``d1_pct``, ``density_pct``."""
    return ["epe_px", *(bp_name(t) for t in thresholds_px), "d1_pct", "density_pct"]


def aggregate(counts: Iterable[ErrorCounts | None]) -> dict[str, float | int | None]:
    """Set aggregates of per-image tallies (of one region, one model).

    ``None`` entries are images where the region is not defined (e.g. no
    non-occluded mask); they are counted in ``n_images_missing``.

    Returns a flat dict:
      ``n_images`` (all entries), ``n_images_empty`` (no evaluated pixel),
      ``n_images_missing`` (region undefined), ``n_px`` (evaluated pixels in all);
      for every metric ``m`` of :func:`metric_names`: ``m_pixel_mean``
      (pixel-weighted over the set) and ``m_image_mean`` (mean of the per-image
      values of images with evaluated pixels); each None when no image has an
      evaluated pixel.
    """
    items = list(counts)
    present = [c for c in items if c is not None]
    scored = [c for c in present if not c.empty]
    thresholds = scored[0].thresholds_px if scored else BAD_PIXEL_THRESHOLDS_PX
    if any(c.thresholds_px != thresholds for c in scored):
        raise ValueError("cannot aggregate tallies made with different bad-pixel thresholds")
    out: dict[str, float | int | None] = {
        "n_images": len(items),
        "n_images_empty": sum(1 for c in present if c.empty),
        "n_images_missing": len(items) - len(present),
        "n_px": sum(c.n_px for c in present),
    }
    total = sum(c.n_px for c in scored)
    pooled = ErrorCounts(
        n_px=total,
        n_predicted=sum(c.n_predicted for c in scored),
        abs_error_sum_px=float(sum(c.abs_error_sum_px for c in scored)),
        thresholds_px=thresholds,
        n_bad=tuple(sum(c.n_bad[i] for c in scored) for i in range(len(thresholds))),
        n_d1=sum(c.n_d1 for c in scored),
    )
    pooled_metrics = pooled.metrics()
    per_image = [c.metrics() for c in scored]
    for name in metric_names(thresholds):
        out[f"{name}_pixel_mean"] = pooled_metrics[name]
        out[f"{name}_image_mean"] = float(np.mean([m[name] for m in per_image])) if per_image else None
    return out


def aggregate_regions(rows: Iterable[Mapping[str, ErrorCounts | None]]) -> dict[str, dict]:
    """:func:`aggregate` per region for a sequence of ``{region: ErrorCounts | None}``."""
    rows = list(rows)
    return {region: aggregate(r.get(region) for r in rows) for region in REGIONS}


__all__ = [
    "BAD_PIXEL_THRESHOLDS_PX",
    "D1_ABS_THRESHOLD_PX",
    "D1_REL_THRESHOLD",
    "REGIONS",
    "METRIC_DEFINITIONS",
    "ErrorCounts",
    "aggregate",
    "aggregate_regions",
    "bad_pixel_pct",
    "bp_name",
    "d1_pct",
    "epe_px",
    "error_counts",
    "evaluated_pixels",
    "fill_missing_background",
    "metric_names",
]
