"""Spatial augmentation: scale and stretch keep the label exact; right-view jitter and erasing leave the label alone."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from train.augment import AugmentConfig, augment_pair
from train.distill import DistillConfig
from train_shards import shifted_pair


def _pair(d: int = 6):
    left, right, label = shifted_pair(64, 96, d, seed=3)
    # Smooth texture: linear resampling of 2x2 blocks is then close to the continuous image.
    left, right = (cv2.GaussianBlur(a, (0, 0), 1.2) for a in (left, right))
    valid = np.isfinite(label)
    return left, right, np.where(valid, label, 0).astype(np.float32), valid


def _warp_error(left, right, target, valid) -> float:
    """Mean |left(x) - right(x - d(x))| over valid pixels away from the borders."""
    h, w = target.shape
    xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    warped = cv2.remap(right.astype(np.float32), xs - target, ys, cv2.INTER_LINEAR)
    inner = valid.copy()
    inner[:4], inner[-4:], inner[:, :24], inner[:, -4:] = False, False, False, False
    return float(np.abs(warped - left.astype(np.float32)).mean(-1)[inner].mean())


def test_scale_and_stretch_scale_the_label_exactly():
    left, right, target, valid = _pair()
    cfg = AugmentConfig(crop=None, photometric=False, spatial=True, scale_log2=(0.5, 0.5), stretch_log2=0.3,
                        stretch_prob=1.0, vjitter_prob=0.0, erase_prob=0.0)
    l2, r2, t2, v2 = augment_pair(left, right, target, valid, cfg, np.random.default_rng(4))
    fx = l2.shape[1] / 96
    assert l2.shape[0] == round(64 * 2**0.5) and abs(fx - 2**0.5) > 0.02  # stretched: x factor != y factor
    assert np.allclose(t2[v2], 6 * fx, atol=1e-4) and v2.mean() > 0.8
    exact = _warp_error(l2, r2, t2, v2)
    unscaled = _warp_error(l2, r2, np.where(v2, 6.0, 0).astype(np.float32), v2)
    assert exact < 4.0 and exact < 0.4 * unscaled, (exact, unscaled)


def test_right_view_jitter_and_erasing_leave_the_left_label_alone():
    left, right, target, valid = _pair()
    base = dict(crop=None, photometric=False, spatial=True, scale_log2=(0.0, 0.0), stretch_prob=0.0)
    plain = augment_pair(left, right, target, valid, AugmentConfig(**base, vjitter_prob=0.0, erase_prob=0.0),
                         np.random.default_rng(1))
    assert np.array_equal(plain[0], left.astype(np.float32)) and np.array_equal(plain[2], target)
    jitter = augment_pair(left, right, target, valid, AugmentConfig(**base, vjitter_prob=1.0, erase_prob=0.0),
                          np.random.default_rng(1))
    diff = np.abs(jitter[1] - right.astype(np.float32)).mean()
    assert 0.5 < diff and np.array_equal(jitter[0], plain[0]) and np.array_equal(jitter[2], target)
    erased = augment_pair(left, right, target, valid, AugmentConfig(**base, vjitter_prob=0.0, erase_prob=1.0),
                          np.random.default_rng(2))
    changed = np.abs(erased[1] - right.astype(np.float32)).max(-1) > 0
    assert 0.005 < changed.mean() < 0.3  # one or two rectangles of the right view
    flat = erased[1][changed]
    assert np.allclose(flat, flat[0], atol=1e-3)  # filled with one colour
    assert np.array_equal(erased[0], plain[0]) and np.array_equal(erased[2], target)


def test_the_trainer_uses_spatial_augmentation_by_default_and_validates_it():
    cfg = DistillConfig(shards="x", out="y").augment_config()
    assert cfg.spatial and cfg.scale_log2 == (-0.2, 0.4)
    assert not AugmentConfig.off().spatial
    with pytest.raises(ValueError, match="scale_log2"):
        AugmentConfig(scale_log2=(0.5, 0.1))
    with pytest.raises(ValueError, match="erase_prob"):
        AugmentConfig(erase_prob=2.0)
