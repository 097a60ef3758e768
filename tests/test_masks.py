"""Tests of stereo_data_engine.masks: mask rules, fractions, decisions, flags, sky."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stereo_data_engine.conventions import MaskFlag, decode_disparity, encode_disparity
from stereo_data_engine.masks import (
    REASON_ALL_SKY,
    REASON_LOW_CONSISTENCY,
    REASON_LOW_VALID,
    REASON_TOO_MUCH_SKY,
    FrameFractions,
    FrameMasks,
    KeepThresholds,
    compute_masks,
    decide_keep,
    decode_mask_flags,
    detect_sky_heuristic,
    encode_mask_flags,
    frame_fractions,
    label_disparity,
    reason_token,
)

H, W = 4, 5


def _frame():
    """A 4x5 frame with one pixel of each situation; returns inputs and truths."""
    disparity = np.full((H, W), 10.0, np.float32)
    disparity[0, 0] = np.nan  # teacher hole
    disparity[0, 1] = 0.0  # non-positive: hole
    disparity[0, 2] = -3.0  # hole
    sky = np.zeros((H, W), bool)
    sky[0, 3:] = True  # (0, 3) has a disparity under the sky, (0, 4) too
    angle = np.full((H, W), 5.0, np.float32)
    angle[1, 0] = 45.0  # disagreement
    angle[1, 1] = 29.999  # just under a 30 deg threshold
    angle[1, 2] = 30.0  # at the threshold: not consistent
    angle[0, 0] = np.nan  # teacher hole -> angle unknown
    angle[2, 0] = np.nan  # mono hole -> angle unknown
    mono_known = np.ones((H, W), bool)
    mono_known[2, 0] = False
    lr = np.ones((H, W), bool)
    lr[3, 0] = False
    lr[0, 0] = True  # claims consistency at a hole: must be dropped
    return disparity, lr, sky, angle, mono_known


# ---------------------------------------------------------------- compute_masks


def test_mask_rules():
    disparity, lr, sky, angle, mono_known = _frame()
    m = compute_masks(disparity, lr, sky, angle, threshold_deg=30.0, mono_known=mono_known)
    expected_valid = np.isfinite(disparity) & (disparity > 0)
    assert np.array_equal(m.teacher_valid, expected_valid)
    assert np.array_equal(m.lr_consistent, lr & expected_valid)
    assert not m.lr_consistent[0, 0]
    assert m.lr_checked and not m.normal_check_skipped
    assert np.array_equal(m.sky, sky)
    assert np.array_equal(m.mono_known, mono_known)
    expected_consistent = np.nan_to_num(angle, nan=180.0) < 30.0
    expected_consistent &= ~sky & expected_valid
    assert np.array_equal(m.normal_consistent, expected_consistent)
    assert m.normal_consistent[1, 1] and not m.normal_consistent[1, 2] and not m.normal_consistent[1, 0]
    assert not m.normal_consistent[0, 3]  # agrees but is sky
    for name in ("teacher_valid", "lr_consistent", "sky", "normal_consistent", "mono_known"):
        arr = getattr(m, name)
        assert arr.dtype == bool and arr.shape == (H, W), name


def test_no_lr_check():
    disparity, _, sky, angle, mono_known = _frame()
    m = compute_masks(disparity, None, sky, angle, threshold_deg=30.0, mono_known=mono_known)
    assert not m.lr_checked
    assert np.array_equal(m.lr_consistent, m.teacher_valid)
    assert frame_fractions(m).lr_consistent_fraction is None
    assert not (encode_mask_flags(m) & MaskFlag.LR_CONSISTENT).any()
    with pytest.raises(ValueError, match="no left-right check"):
        encode_mask_flags(m, lr_checked=True)


def test_skipped_normal_check():
    disparity, lr, sky, _, _ = _frame()
    m = compute_masks(disparity, lr, sky, None, threshold_deg=30.0)
    assert m.normal_check_skipped
    assert not m.normal_consistent.any() and not m.mono_known.any()
    f = frame_fractions(m)
    assert f.consistent_fraction is None and f.num_checked == 0
    # Only the sky and validity rules apply.
    assert decide_keep(f, KeepThresholds(min_consistent=1.0)) is None
    assert not (encode_mask_flags(m) & MaskFlag.NORMAL_CONSISTENT).any()


def test_no_sky_detector():
    disparity, lr, _, angle, mono_known = _frame()
    m = compute_masks(disparity, lr, None, angle, threshold_deg=30.0, mono_known=mono_known)
    assert not m.sky.any()
    assert frame_fractions(m).sky_fraction == 0.0


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(lr_consistent=np.ones((H, W), np.uint8)), "lr_consistent must be a bool"),
        (dict(sky=np.ones((H, W + 1), bool)), "sky must have shape"),
        (dict(normal_angle_deg=np.zeros((H, W + 1), np.float32)), "normal_angle_deg must have shape"),
        (dict(threshold_deg=0.0), "threshold_deg"),
        (dict(disparity=np.ones((H, W, 1), np.float32)), r"disparity must be \(H, W\)"),
        (dict(disparity=np.ones((H, W), np.int32)), "float"),
    ],
)
def test_compute_masks_errors(change, match):
    disparity, lr, sky, angle, mono_known = _frame()
    args = dict(
        disparity=disparity, lr_consistent=lr, sky=sky, normal_angle_deg=angle, threshold_deg=30.0, mono_known=mono_known
    )
    args.update(change)
    with pytest.raises((ValueError, TypeError), match=match):
        compute_masks(**args)


def test_mono_known_without_angle_is_an_error():
    disparity, lr, sky, _, mono_known = _frame()
    with pytest.raises(ValueError, match="pass both or neither"):
        compute_masks(disparity, lr, sky, None, threshold_deg=30.0, mono_known=mono_known)


def test_inferred_mono_known_matches_exact_where_teacher_normal_is_known():
    from stereo_data_engine.conventions import intrinsics_from_fov
    from stereo_data_engine.normals import normal_angle_deg, normals_from_depth, normals_from_disparity

    h, w = 24, 32
    K = intrinsics_from_fov(w, h, 60.0)
    disparity = np.full((h, w), 20.0, np.float32)
    disparity[5:8, 5:9] = np.nan  # teacher hole
    disparity[15, 20] = np.nan  # a teacher hole that overlaps a mono hole
    depth = np.full((h, w), K[0, 0] / 20.0, np.float32)
    depth[12:14, 24:28] = np.nan  # mono hole
    depth[15, 21] = np.nan
    teacher_n = normals_from_disparity(disparity, K)
    mono_n = normals_from_depth(depth, K)
    angle = normal_angle_deg(teacher_n, mono_n)
    exact_known = np.isfinite(mono_n[..., 0])
    exact = compute_masks(disparity, None, None, angle, threshold_deg=10.0, mono_known=exact_known)
    inferred = compute_masks(disparity, None, None, angle, threshold_deg=10.0)
    teacher_known = np.isfinite(teacher_n[..., 0])
    assert np.array_equal(inferred.mono_known[teacher_known], exact_known[teacher_known])
    assert np.all(inferred.mono_known[~teacher_known])  # both unknown -> counted against the frame
    assert not inferred.mono_known[12, 25]  # a pure mono hole is recognised
    assert np.array_equal(inferred.normal_consistent, exact.normal_consistent)
    assert frame_fractions(inferred).consistent_fraction < frame_fractions(exact).consistent_fraction


# ---------------------------------------------------------------- fractions


def test_fraction_definitions():
    disparity, lr, sky, angle, mono_known = _frame()
    m = compute_masks(disparity, lr, sky, angle, threshold_deg=30.0, mono_known=mono_known)
    f = frame_fractions(m)
    non_sky = ~sky
    assert f.num_pixels == H * W
    assert f.num_non_sky == non_sky.sum()
    assert f.sky_fraction == pytest.approx(sky.sum() / (H * W))
    assert f.valid_fraction == pytest.approx((m.teacher_valid & non_sky).sum() / non_sky.sum())
    checked = non_sky & mono_known
    assert f.num_checked == checked.sum()
    # Teacher holes (0,0), (0,1), (0,2) are in the denominator and not consistent;
    # the mono hole (2,0) is out of it.
    assert checked[0, 0] and not checked[2, 0]
    assert f.consistent_fraction == pytest.approx((m.normal_consistent & checked).sum() / checked.sum())
    assert f.lr_consistent_fraction == pytest.approx((m.lr_consistent & non_sky).sum() / non_sky.sum())


def test_all_sky_frame_has_no_division_by_zero():
    disparity = np.full((H, W), 10.0, np.float32)
    sky = np.ones((H, W), bool)
    angle = np.zeros((H, W), np.float32)
    m = compute_masks(disparity, np.ones((H, W), bool), sky, angle, threshold_deg=30.0, mono_known=np.ones((H, W), bool))
    f = frame_fractions(m)
    assert (f.valid_fraction, f.sky_fraction, f.consistent_fraction, f.lr_consistent_fraction) == (0.0, 1.0, 0.0, 0.0)
    reason = decide_keep(f)
    assert reason_token(reason) == REASON_ALL_SKY


# ---------------------------------------------------------------- decide_keep


def _fractions(valid=0.9, sky=0.2, consistent=0.8, num_checked=100):
    return FrameFractions(
        valid_fraction=valid,
        sky_fraction=sky,
        consistent_fraction=consistent,
        lr_consistent_fraction=None,
        num_pixels=1000,
        num_non_sky=round(1000 * (1 - sky)),
        num_checked=num_checked,
    )


def test_keep():
    assert decide_keep(_fractions()) is None
    assert decide_keep(_fractions(consistent=0.6)) is None  # >= 60% keeps


@pytest.mark.parametrize(
    "fractions, token, numbers",
    [
        (_fractions(sky=0.95), REASON_TOO_MUCH_SKY, ("0.950", "0.900")),
        (_fractions(valid=0.12), REASON_LOW_VALID, ("0.120", "0.300")),
        (_fractions(consistent=0.42), REASON_LOW_CONSISTENCY, ("0.420", "0.600")),
        (_fractions(consistent=0.0, num_checked=0), REASON_LOW_CONSISTENCY, ("0.000", "0.600")),
    ],
)
def test_rejection_reasons(fractions, token, numbers):
    reason = decide_keep(fractions, KeepThresholds())
    assert reason is not None and reason.startswith(token + ": ")
    assert reason_token(reason) == token
    for number in numbers:
        assert number in reason


def test_first_failing_rule_is_reported():
    reason = decide_keep(_fractions(sky=0.95, valid=0.1, consistent=0.1))
    assert reason_token(reason) == REASON_TOO_MUCH_SKY


def test_thresholds_are_checked():
    with pytest.raises(ValueError, match="min_consistent"):
        KeepThresholds(min_consistent=1.5)
    assert KeepThresholds().min_consistent == 0.6


# ---------------------------------------------------------------- flags and label


def test_flags_round_trip():
    disparity, lr, sky, angle, mono_known = _frame()
    m = compute_masks(disparity, lr, sky, angle, threshold_deg=30.0, mono_known=mono_known)
    code = encode_mask_flags(m)
    assert code.dtype == np.uint8 and code.shape == (H, W)
    expected = (
        m.teacher_valid * int(MaskFlag.TEACHER_VALID)
        + m.normal_consistent * int(MaskFlag.NORMAL_CONSISTENT)
        + m.sky * int(MaskFlag.SKY)
        + m.lr_consistent * int(MaskFlag.LR_CONSISTENT)
    )
    assert np.array_equal(code, expected)
    decoded = decode_mask_flags(code)
    assert set(decoded) == {"teacher_valid", "normal_consistent", "sky", "lr_consistent"}
    for name, arr in decoded.items():
        assert np.array_equal(arr, getattr(m, name)), name
    # Through a PNG, as mask.png.
    ok, png = cv2.imencode(".png", code)
    assert ok
    assert np.array_equal(cv2.imdecode(png, cv2.IMREAD_UNCHANGED), code)
    # Opting out of flag 8 even though the check ran.
    assert not decode_mask_flags(encode_mask_flags(m, lr_checked=False))["lr_consistent"].any()


def test_decode_rejects_foreign_masks():
    with pytest.raises(ValueError, match="unknown bits"):
        decode_mask_flags(np.full((2, 2), 255, np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        decode_mask_flags(np.zeros((2, 2), np.uint16))


def test_label_disparity():
    disparity, lr, sky, angle, mono_known = _frame()
    m = compute_masks(disparity, lr, sky, angle, threshold_deg=30.0, mono_known=mono_known)
    label = label_disparity(disparity, m)
    assert label.dtype == np.float32
    assert np.all(label[sky] == 0.0)
    assert np.all(np.isnan(label[~m.teacher_valid & ~sky]))
    keep = m.teacher_valid & ~sky
    assert np.array_equal(label[keep], disparity[keep])
    # disp.png: sky and holes both encode as 0 ("no label or sky").
    decoded = decode_disparity(encode_disparity(label))
    assert np.all(np.isnan(decoded[sky | ~m.teacher_valid]))
    with pytest.raises(ValueError, match="does not match"):
        label_disparity(disparity[:, :-1], m)


# ---------------------------------------------------------------- sky heuristic

SH, SW = 120, 200
BAND = 40  # rows of sky at the top


def _sky_scene(seed: int = 0):
    """Smooth vertical sky gradient in the top BAND rows over random texture;
    the teacher has no disparity in the sky and 25 px elsewhere."""
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 256, (SH, SW, 3), dtype=np.uint8)
    image = cv2.GaussianBlur(image, (0, 0), 0.8)  # texture with some spatial correlation
    ramp = np.linspace(235.0, 190.0, BAND)[:, None, None]  # ~1 grey level per row
    image[:BAND] = np.broadcast_to(ramp * np.array([0.55, 0.75, 1.0]), (BAND, SW, 3)).astype(np.uint8)
    disparity = np.full((SH, SW), 25.0, np.float32)
    disparity[:BAND] = np.nan
    return image, disparity


def test_sky_band_detected():
    image, disparity = _sky_scene()
    sky = detect_sky_heuristic(image, disparity)
    assert sky.dtype == bool and sky.shape == (SH, SW)
    assert sky[:BAND].mean() > 0.85  # stops a few pixels short of the skyline
    assert not sky[BAND:].any()


def test_far_teacher_values_count_as_sky_but_near_ones_do_not():
    image, disparity = _sky_scene()
    disparity[:BAND] = 0.3  # the teacher answered, with a tiny disparity
    assert detect_sky_heuristic(image, disparity)[:BAND].mean() > 0.85
    disparity[:BAND] = 8.0  # a near, smooth surface (a wall) is not sky
    assert not detect_sky_heuristic(image, disparity).any()
    # With a shifted pair the caller raises the limit accordingly.
    assert detect_sky_heuristic(image, disparity, max_sky_disparity=9.0)[:BAND].mean() > 0.85


def test_smooth_region_away_from_top_is_not_sky():
    image, disparity = _sky_scene()
    image[70:110, 50:150] = 128  # flat patch
    disparity[70:110, 50:150] = np.nan  # that the teacher could not match
    sky = detect_sky_heuristic(image, disparity)
    assert not sky[BAND:].any()
    assert sky[:BAND].mean() > 0.85


def test_textured_top_region_is_not_sky():
    image, disparity = _sky_scene()
    rng = np.random.default_rng(3)
    image[:BAND, :80] = rng.integers(0, 256, (BAND, 80, 3), dtype=np.uint8)  # e.g. a tree
    sky = detect_sky_heuristic(image, disparity)
    assert not sky[:BAND, :70].any()
    assert sky[:BAND, 95:].mean() > 0.85


def test_small_top_components_are_dropped():
    image, disparity = _sky_scene()
    rng = np.random.default_rng(4)
    image[:BAND] = rng.integers(0, 256, (BAND, SW, 3), dtype=np.uint8)  # no sky band...
    image[:30, 80:120] = 200  # ...but a smooth 30x40 patch at the top: 5% of the image
    assert detect_sky_heuristic(image, disparity, min_area_fraction=0.01)[:30, 80:120].mean() > 0.3
    assert not detect_sky_heuristic(image, disparity, min_area_fraction=0.1).any()


def test_sky_on_wide_frame_is_downsampled_and_upsampled():
    image, disparity = _sky_scene()
    wide = cv2.resize(image, (SW * 4, SH * 4), interpolation=cv2.INTER_NEAREST)
    wide_disp = cv2.resize(disparity, (SW * 4, SH * 4), interpolation=cv2.INTER_NEAREST)
    sky = detect_sky_heuristic(wide, wide_disp, max_working_width=SW * 2)
    assert sky.shape == (SH * 4, SW * 4)
    assert sky[: BAND * 4].mean() > 0.85 and not sky[BAND * 4 :].any()


@pytest.mark.parametrize(
    "image, disparity, kwargs, match",
    [
        (np.zeros((SH, SW), np.uint8), np.zeros((SH, SW), np.float32), {}, r"uint8 \(H, W, 3\)"),
        (np.zeros((SH, SW, 3), np.float32), np.zeros((SH, SW), np.float32), {}, r"uint8 \(H, W, 3\)"),
        (np.zeros((SH, SW, 3), np.uint8), np.zeros((SH, SW + 1), np.float32), {}, "image's shape"),
        (np.zeros((SH, SW, 3), np.uint8), np.zeros((SH, SW), np.float32), dict(texture_threshold=0), "texture"),
        (np.zeros((SH, SW, 3), np.uint8), np.zeros((SH, SW), np.float32), dict(min_area_fraction=2), "min_area"),
    ],
)
def test_sky_errors(image, disparity, kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        detect_sky_heuristic(image, disparity, **kwargs)


def test_frame_masks_are_immutable():
    disparity, lr, sky, angle, mono_known = _frame()
    m = compute_masks(disparity, lr, sky, angle, threshold_deg=30.0, mono_known=mono_known)
    with pytest.raises(AttributeError):
        m.sky = np.zeros((H, W), bool)
    assert isinstance(m, FrameMasks) and m.shape == (H, W)


def test_sky_on_a_real_photo():
    data = pytest.importorskip("skimage.data")
    gray = data.camera()  # 512x512: sky above a skyline at ~row 150, grass below row ~250
    image = np.repeat(gray[..., None], 3, axis=2)
    sky = detect_sky_heuristic(image, np.full(gray.shape, np.nan, np.float32))
    assert sky[:40, 10:150].mean() > 0.95  # open sky, top left
    assert not sky[260:].any()  # grass, coat and tripod
