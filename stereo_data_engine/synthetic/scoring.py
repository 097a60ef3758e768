"""Scoring a disparity label against ground truth: EPE, bad-pixel rates, coverage."""

from __future__ import annotations

import numpy as np


def label_accuracy(pred_disp: np.ndarray, gt_disp: np.ndarray, label_mask: np.ndarray) -> dict[str, float]:
    """Accuracy of a disparity label against ground truth, per pixel.

    pred_disp, gt_disp: float (H, W) disparity in px; NaN or non-finite pred is
    "no label". label_mask: bool (H, W), the pixels the label claims.

    Evaluated pixels: ``label_mask & (gt > 0) & finite(pred)`` (``gt == 0`` is
    sky or unknown). Returns

    - ``epe_px``: mean |pred - gt| over evaluated pixels (px, per pixel);
    - ``bad1_pct`` / ``bad3_pct``: % of evaluated pixels with error > 1 / > 3 px;
    - ``num_pixels``: evaluated pixels;
    - ``num_unlabelled``: pixels in ``label_mask & (gt > 0)`` whose pred is not
      finite (excluded above);
    - ``coverage_pct``: evaluated pixels as % of all ``gt > 0`` pixels.

    Metrics are NaN when no pixel is evaluated.
    """
    pred = np.asarray(pred_disp, dtype=np.float64)
    gt = np.asarray(gt_disp, dtype=np.float64)
    mask = np.asarray(label_mask)
    if pred.shape != gt.shape or mask.shape != gt.shape or gt.ndim != 2:
        raise ValueError(f"shapes must match (H, W): pred {pred.shape}, gt {gt.shape}, mask {mask.shape}")
    if mask.dtype != np.bool_:
        raise ValueError(f"label_mask must be bool, got {mask.dtype}")
    with np.errstate(invalid="ignore"):
        has_gt = np.isfinite(gt) & (gt > 0)
    claimed = mask & has_gt
    ok = claimed & np.isfinite(pred)
    n = int(ok.sum())
    n_gt = int(has_gt.sum())
    if n == 0:
        epe = bad1 = bad3 = float("nan")
    else:
        err = np.abs(pred[ok] - gt[ok])
        epe = float(err.mean())
        bad1 = float(100.0 * np.mean(err > 1.0))
        bad3 = float(100.0 * np.mean(err > 3.0))
    return {
        "epe_px": epe,
        "bad1_pct": bad1,
        "bad3_pct": bad3,
        "num_pixels": n,
        "num_unlabelled": int(claimed.sum()) - n,
        "coverage_pct": float(100.0 * n / n_gt) if n_gt else float("nan"),
    }
