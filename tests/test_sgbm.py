"""SGBM teacher on synthetic planes with known disparity."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stereo_data_engine.backends.base import BackendConfigError, FrameRef, TeacherOutput
from stereo_data_engine.backends.sgbm import SGBMTeacher

H, W = 120, 240
REF = FrameRef(key="synthetic_000000")


def _texture(h, w, seed=0):
    """Band-limited multi-scale RGB noise, uint8 (h, w, 3)."""
    rng = np.random.default_rng(seed)
    acc = np.zeros((h, w, 3), np.float32)
    for s in (2, 4, 8, 16):
        small = rng.random((h // s + 3, w // s + 3, 3)).astype(np.float32)
        acc += cv2.resize(small, (w + 3 * s, h + 3 * s), interpolation=cv2.INTER_CUBIC)[s : s + h, s : s + w]
    acc = (acc - acc.min()) / (acc.max() - acc.min())
    return (acc * 255).astype(np.uint8)


def _plane(d: float, seed=0):
    """Fronto-parallel plane with disparity d: left(x) = tex(x), right(x) =
    tex(x + d), so a texture point at x_left appears at x_left - d."""
    tex = _texture(H, W + 64, seed)
    left = np.ascontiguousarray(tex[:, 32 : 32 + W])
    m = np.float32([[1, 0, -(32 + d)], [0, 1, 0]])  # forward warp: content moves left by 32 + d
    right = cv2.warpAffine(tex, m, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    return left, right


@pytest.fixture(scope="module")
def teacher():
    return SGBMTeacher()


@pytest.mark.parametrize("d", [10.0, 12.5, 23.25])
def test_plane_disparity(teacher, d):
    left, right = _plane(d)
    out = teacher(left, right, min_disparity=0, num_disparities=48, ref=REF)
    assert isinstance(out, TeacherOutput)
    assert out.disparity.dtype == np.float32 and out.disparity.shape == (H, W)
    assert out.lr_consistent.dtype == bool and out.lr_consistent.shape == (H, W)
    inner = out.disparity[8:-8, 48:-8]  # away from the borders (left one is occluded up to d)
    assert np.isfinite(inner).mean() > 0.95
    assert np.nanmedian(inner) == pytest.approx(d, abs=0.25)
    assert out.lr_consistent[8:-8, 48:-8].mean() > 0.9
    # lr_consistent implies a finite disparity
    assert not np.any(out.lr_consistent & ~np.isfinite(out.disparity))


def test_left_border_is_covered_by_padding(teacher):
    """Without padding SGBM leaves x < min_d + num_d invalid; with it every
    pixel whose match is inside the right view gets an answer."""
    d = 6.0
    left, right = _plane(d)
    out = teacher(left, right, min_disparity=0, num_disparities=64, ref=REF)
    band = out.disparity[8:-8, int(d) + 4 : 64]
    assert np.isfinite(band).mean() > 0.9
    assert np.nanmedian(band) == pytest.approx(d, abs=0.25)


def test_occluder_only_in_left_view_is_lr_inconsistent(teacher):
    d = 10.0
    left, right = _plane(d)
    left = left.copy()
    patch = _texture(40, 60, seed=7)  # unrelated texture, absent from the right view
    left[40:80, 120:180] = patch
    out = teacher(left, right, min_disparity=0, num_disparities=48, ref=REF)
    inside = out.lr_consistent[45:75, 125:175]
    outside = out.lr_consistent[8:-8, 48:100]
    assert inside.mean() < 0.2, inside.mean()
    assert outside.mean() > 0.9


def test_search_range_is_respected(teacher):
    d = 40.0
    left, right = _plane(d)
    # the true disparity is inside [32, 64): found
    out = teacher(left, right, min_disparity=32, num_disparities=32, ref=REF)
    assert np.nanmedian(out.disparity[8:-8, 72:-8]) == pytest.approx(d, abs=0.25)
    # outside [48, 80): no answer may leave the window, and the plane is not found
    out = teacher(left, right, min_disparity=48, num_disparities=32, ref=REF)
    vals = out.disparity[np.isfinite(out.disparity)]
    assert vals.size == 0 or (vals.min() >= 48 and vals.max() < 80)
    assert out.lr_consistent[8:-8, 88:-8].mean() < 0.5


def test_negative_disparities(teacher):
    d = -6.5  # right view shifted the other way (a converged rig)
    left, right = _plane(d)
    out = teacher(left, right, min_disparity=-16, num_disparities=32, ref=REF)
    inner = out.disparity[8:-8, 24:-24]
    assert np.nanmedian(inner) == pytest.approx(d, abs=0.25)
    assert out.lr_consistent[8:-8, 24:-24].mean() > 0.9
    # x >= W + min_disparity would be invalid without right padding; matches
    # exist up to x = W - 1 + d
    band = out.disparity[8:-8, W - 16 : W - 9]
    assert np.isfinite(band).mean() > 0.9 and np.nanmedian(band) == pytest.approx(d, abs=0.25)


def test_deterministic():
    left, right = _plane(12.5, seed=3)
    a = SGBMTeacher()(left, right, min_disparity=0, num_disparities=32, ref=REF)
    t = SGBMTeacher()
    b = t(left, right, min_disparity=0, num_disparities=32, ref=REF)
    t(left[:, ::-1].copy(), right, min_disparity=0, num_disparities=64, ref=REF)  # another call in between
    c = t(left, right, min_disparity=0, num_disparities=32, ref=REF)
    old = cv2.getNumThreads()
    try:
        cv2.setNumThreads(1)
        e = t(left, right, min_disparity=0, num_disparities=32, ref=REF)
    finally:
        cv2.setNumThreads(old)
    for other in (b, c, e):
        assert np.array_equal(a.disparity, other.disparity, equal_nan=True)
        assert np.array_equal(a.lr_consistent, other.lr_consistent)


def test_input_validation(teacher):
    left, right = _plane(10.0)
    with pytest.raises(ValueError, match="differ in shape"):
        teacher(left, right[:, :-16], min_disparity=0, num_disparities=32, ref=REF)
    with pytest.raises(ValueError, match="must be a uint8 array, got float32"):
        teacher(left.astype(np.float32), right, min_disparity=0, num_disparities=32, ref=REF)
    with pytest.raises(ValueError, match=r"must be \(H, W, 3\) RGB"):
        teacher(left[:, :, 0], right[:, :, 0], min_disparity=0, num_disparities=32, ref=REF)
    with pytest.raises(ValueError, match="positive multiple of 16"):
        teacher(left, right, min_disparity=0, num_disparities=40, ref=REF)
    with pytest.raises(ValueError, match="positive multiple of 16"):
        teacher(left, right, min_disparity=0, num_disparities=0, ref=REF)
    with pytest.raises(ValueError, match="min_disparity must be an int"):
        teacher(left, right, min_disparity=1.5, num_disparities=32, ref=REF)
    with pytest.raises(ValueError, match="does not fit"):
        teacher(left, right, min_disparity=0, num_disparities=256, ref=REF)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"block_size": 4}, "block_size must be an odd int"),
        ({"p1_factor": 40}, "p1_factor < p2_factor"),
        ({"uniqueness_ratio": -1}, "uniqueness_ratio"),
        ({"lr_threshold_px": 0}, "lr_threshold_px must be > 0"),
        ({"mode": "bm"}, "mode must be one of 3way, sgbm, hh"),
    ],
)
def test_bad_options(kwargs, match):
    with pytest.raises(BackendConfigError, match=match):
        SGBMTeacher(**kwargs)


def test_identity_records_the_options():
    t = SGBMTeacher(block_size=7, lr_threshold_px=0.5)
    assert t.identity.kind == "sgbm" and t.identity.spec == "sgbm"
    p = t.identity.params
    assert p["block_size"] == 7 and p["P1"] == 8 * 3 * 49 and p["P2"] == 32 * 3 * 49
    assert p["lr_threshold_px"] == 0.5 and p["mode"] == "3way"
    assert t.identity.to_json()["params"]["opencv"] == cv2.__version__
