"""Metrics against values computed by hand on small arrays."""

from __future__ import annotations

import math

import numpy as np
import pytest

from train.metrics import (
    BAD_PIXEL_THRESHOLDS_PX,
    aggregate,
    aggregate_regions,
    bad_pixel_pct,
    bp_name,
    d1_pct,
    epe_px,
    error_counts,
    fill_missing_background,
    metric_names,
)

NAN = np.nan

# Errors 0.4, 1.5, 4, 4, 6 px on the five pixels with ground truth ([0, 2] is unknown).
GT = np.array([[10.0, 20.0, NAN], [40.0, 100.0, 60.0]], np.float32)
PRED = np.array([[10.4, 21.5, 0.0], [44.0, 104.0, 66.0]], np.float32)


def test_hand_computed_values():
    c = error_counts(PRED, GT)
    assert c.n_px == 5 and c.n_predicted == 5
    assert c.epe_px == pytest.approx((0.4 + 1.5 + 4 + 4 + 6) / 5, abs=1e-6)  # 3.18 px
    expected_bp = {0.5: 80.0, 1.0: 80.0, 2.0: 60.0, 3.0: 60.0, 4.0: 20.0}  # 4 px is not > 4 px
    for t, pct in expected_bp.items():
        assert c.bad_pixel_pct(t) == pytest.approx(pct)
        assert bad_pixel_pct(PRED, GT, t) == pytest.approx(pct)
    # D1: 4 px at gt 40 (> 2 px) yes; 4 px at gt 100 (not > 5 px) no; 6 px at gt 60 (> 3 px) yes.
    assert c.d1_pct == pytest.approx(40.0)
    assert d1_pct(PRED, GT) == pytest.approx(40.0)
    assert epe_px(PRED, GT) == pytest.approx(3.18, abs=1e-6)
    assert c.density_pct == 100.0


def test_thresholds_are_strict():
    gt = np.full((1, 4), 50.0, np.float32)
    pred = gt + np.array([[0.5, 1.0, 3.0, 2.5]], np.float32)  # exact float32 values
    assert bad_pixel_pct(pred, gt, 0.5) == 75.0  # 0.5 is not > 0.5
    assert bad_pixel_pct(pred, gt, 1.0) == 50.0
    assert bad_pixel_pct(pred, gt, 3.0) == 0.0
    # D1 needs > 3 px: 3.0 exactly is not an outlier even though 3 > 5% of 50 (2.5).
    assert d1_pct(pred, gt) == 0.0


def test_mask_selects_pixels():
    mask = np.array([[True, True, True], [False, True, False]])
    c = error_counts(PRED, GT, mask)
    assert c.n_px == 3  # [0, 2] has no ground truth, two are masked out
    assert c.epe_px == pytest.approx((0.4 + 1.5 + 4.0) / 3, abs=1e-6)
    assert c.bad_pixel_pct(4.0) == 0.0
    assert c.d1_pct == 0.0  # the only 4 px error is at gt 100


def test_image_without_valid_pixels_is_none_not_nan():
    gt = np.full((2, 2), NAN, np.float32)
    c = error_counts(np.zeros((2, 2), np.float32), gt)
    assert c.empty and c.n_px == 0
    assert c.epe_px is None and c.d1_pct is None and c.bad_pixel_pct(2.0) is None
    assert epe_px(np.zeros((2, 2)), gt) is None
    # A mask that excludes everything is just as empty.
    assert error_counts(PRED, GT, np.zeros(GT.shape, bool)).empty


def test_aggregate_pixel_vs_image_mean_and_empty_images():
    # image A: 1 pixel, error 1 px; image B: 3 pixels, error 3 px each; image C: no ground truth.
    a = error_counts(np.array([[11.0]]), np.array([[10.0]]))
    b = error_counts(np.full((1, 3), 13.0), np.full((1, 3), 10.0))
    c = error_counts(np.zeros((2, 2)), np.full((2, 2), NAN))
    agg = aggregate([a, b, c, None])
    assert agg["n_images"] == 4 and agg["n_images_empty"] == 1 and agg["n_images_missing"] == 1
    assert agg["n_px"] == 4
    assert agg["epe_px_pixel_mean"] == pytest.approx((1 + 3 * 3) / 4)  # 2.5
    assert agg["epe_px_image_mean"] == pytest.approx((1 + 3) / 2)  # 2.0: the empty image is excluded
    assert agg["bp2_pct_pixel_mean"] == pytest.approx(75.0)  # 3 of 4 pixels
    assert agg["bp2_pct_image_mean"] == pytest.approx(50.0)  # (0 + 100) / 2
    assert agg["d1_pct_pixel_mean"] == pytest.approx(0.0)  # 3 px is not > 3 px
    for key, value in agg.items():
        assert not (isinstance(value, float) and math.isnan(value)), key


def test_aggregate_of_only_empty_images():
    c = error_counts(np.zeros((1, 2)), np.full((1, 2), NAN))
    agg = aggregate([c, c])
    assert agg["n_images_empty"] == 2 and agg["n_px"] == 0
    assert agg["epe_px_pixel_mean"] is None and agg["epe_px_image_mean"] is None
    assert aggregate([])["n_images"] == 0


def test_aggregate_regions():
    nonocc = error_counts(PRED, GT, np.array([[True, False, False], [False, False, False]]))
    full = error_counts(PRED, GT)
    out = aggregate_regions([{"nonocc": nonocc, "all": full}, {"nonocc": None, "all": full}])
    assert out["nonocc"]["n_images_missing"] == 1
    assert out["nonocc"]["epe_px_pixel_mean"] == pytest.approx(0.4, abs=1e-6)
    assert out["all"]["n_px"] == 10


def test_missing_predictions_are_filled_with_the_background_and_counted():
    gt = np.array([[10.0, 15.0, 20.0, 20.0]], np.float32)
    pred = np.array([[10.0, NAN, 20.0, np.inf]], np.float32)
    c = error_counts(pred, gt)
    # [1] takes min(10, 20) = 10 (error 5); [3] is extrapolated from [2] = 20 (error 0).
    assert c.epe_px == pytest.approx(5 / 4)
    assert c.density_pct == pytest.approx(50.0)
    assert c.bad_pixel_pct(4.0) == pytest.approx(25.0)


def test_fill_missing_background():
    d = np.array(
        [
            [NAN, 5.0, NAN, NAN, 9.0, NAN],
            [NAN, NAN, NAN, NAN, NAN, NAN],
            [1.0, NAN, 3.0, 3.0, 3.0, 3.0],
        ],
        np.float32,
    )
    f = fill_missing_background(d)
    np.testing.assert_array_equal(f[0], [5, 5, 5, 5, 9, 9])
    np.testing.assert_array_equal(f[2], [1, 1, 3, 3, 3, 3])
    np.testing.assert_array_equal(f[1], f[0])  # an empty row copies the nearest row (above on ties)
    assert np.isnan(d).sum() == 11  # the input is untouched
    np.testing.assert_array_equal(fill_missing_background(np.full((2, 3), NAN)), np.zeros((2, 3)))


def test_bad_arguments():
    with pytest.raises(ValueError, match="differ in shape"):
        error_counts(np.zeros((2, 3)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="bool"):
        error_counts(PRED, GT, np.ones(GT.shape, np.uint8))
    with pytest.raises(ValueError, match="> 0"):
        error_counts(PRED, GT, thresholds_px=(0.0,))
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        error_counts(np.zeros((1, 2, 3)), np.zeros((1, 2, 3)))
    with pytest.raises(KeyError):
        error_counts(PRED, GT, thresholds_px=(1.0,)).bad_pixel_pct(2.0)
    with pytest.raises(ValueError, match="different bad-pixel thresholds"):
        aggregate([error_counts(PRED, GT, thresholds_px=(1.0,)), error_counts(PRED, GT, thresholds_px=(2.0,))])


def test_names():
    assert [bp_name(t) for t in BAD_PIXEL_THRESHOLDS_PX] == ["bp0_5_pct", "bp1_pct", "bp2_pct", "bp3_pct", "bp4_pct"]
    assert metric_names() == ["epe_px", "bp0_5_pct", "bp1_pct", "bp2_pct", "bp3_pct", "bp4_pct", "d1_pct", "density_pct"]
    assert set(error_counts(PRED, GT).metrics()) == set(metric_names())
