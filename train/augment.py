"""Training augmentation of a stereo pair: spatial (scale, stretch, right-view jitter, occlusion erasing), crop, flip, photometric.

The crop window is the same in both eyes, padding is at the bottom/right, a
vertical flip keeps rows, and the photometric changes are per pixel (the right
eye may draw its own factors): none of these moves a disparity. The spatial
augmentation of the method's recipe (``spatial``, off in :meth:`AugmentConfig.off`)
changes geometry on purpose, each change with its label consequence:

- scale ``s`` and stretch (x scaled by ``s·t``, y by ``s``): both eyes resized
  alike, the label resized (nearest: no blending across depth edges) and
  multiplied by the x factor, so it stays exact;
- vertical jitter of the right view by up to ``vjitter_px`` (sub-pixel): the
  label is unchanged; it teaches tolerance of imperfect rectification;
- occlusion erasing: rectangles of the right view replaced by its mean colour;
  the left label is unchanged (the matcher must infer it from context, as at a
  real occlusion).
Horizontal flips are not offered (see :mod:`train.loader`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np

DEFAULT_CROP = (320, 736)  # the teacher recipe's training crop (H, W)


@dataclass(frozen=True)
class AugmentConfig:
    """Crop and photometric augmentation of a pair (see :func:`augment_pair`).

    ``crop``: (H, W) output size, or None for the full image (then batches need
    equal image sizes, e.g. batch 1). An image smaller than the crop is padded
    at the bottom/right (edge-replicated pixels, unsupervised), which leaves
    every pixel's ``x`` and so its disparity unchanged.
    Photometric factors are drawn uniformly: gamma in ``gamma`` (applied first),
    brightness, contrast (about mid-grey) and saturation in ``[1 − a, 1 + a]``, hue
    as a rotation of the chroma plane (YIQ) by up to ``hue`` of a full turn. With probability
    ``asymmetric_prob`` the right eye draws its own factors (real cameras differ).
    """

    crop: tuple[int, int] | None = DEFAULT_CROP
    photometric: bool = True
    brightness: float = 0.4
    contrast: float = 0.4
    saturation: float = 0.4
    hue: float = 0.05
    gamma: tuple[float, float] = (0.8, 1.2)
    asymmetric_prob: float = 0.2
    vflip_prob: float = 0.0
    spatial: bool = False
    scale_log2: tuple[float, float] = (-0.2, 0.4)
    stretch_log2: float = 0.2
    stretch_prob: float = 0.8
    vjitter_px: float = 1.0
    vjitter_prob: float = 0.5
    erase_prob: float = 0.5
    erase_max: int = 2

    def __post_init__(self) -> None:
        if self.crop is not None:
            object.__setattr__(self, "crop", tuple(int(c) for c in self.crop))
            if len(self.crop) != 2 or min(self.crop) < 1:
                raise ValueError(f"crop must be (H, W) with positive sizes, got {self.crop}")
        object.__setattr__(self, "gamma", tuple(float(g) for g in self.gamma))
        for name in ("brightness", "contrast", "saturation"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {getattr(self, name)}")
        if not 0.0 <= self.hue <= 0.5:
            raise ValueError(f"hue must be in [0, 0.5] (fraction of a turn), got {self.hue}")
        if len(self.gamma) != 2 or not 0 < self.gamma[0] <= self.gamma[1]:
            raise ValueError(f"gamma must be (low, high) with 0 < low <= high, got {self.gamma}")
        for name in ("asymmetric_prob", "vflip_prob", "stretch_prob", "vjitter_prob", "erase_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be a probability, got {getattr(self, name)}")
        object.__setattr__(self, "scale_log2", tuple(float(v) for v in self.scale_log2))
        if len(self.scale_log2) != 2 or not -2 <= self.scale_log2[0] <= self.scale_log2[1] <= 2:
            raise ValueError(f"scale_log2 must be (low, high) with -2 <= low <= high <= 2, got {self.scale_log2}")
        if not 0 <= self.stretch_log2 <= 1 or not 0 <= self.vjitter_px <= 4 or self.erase_max < 0:
            raise ValueError("stretch_log2 must be in [0, 1], vjitter_px in [0, 4] px, erase_max >= 0")

    @staticmethod
    def off(crop: tuple[int, int] | None = None) -> "AugmentConfig":
        """No photometric change, no flip; optionally still a random crop."""
        return AugmentConfig(crop=crop, photometric=False)


_RGB_TO_YIQ = np.array([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])
_YIQ_TO_RGB = np.linalg.inv(_RGB_TO_YIQ)


class _Photometric(NamedTuple):
    gamma: float
    affine: np.ndarray  # float32 (3, 4): brightness, contrast, saturation and hue in one map


def _draw_photometric(cfg: AugmentConfig, rng: np.random.Generator) -> _Photometric:
    b = rng.uniform(1 - cfg.brightness, 1 + cfg.brightness)
    c = rng.uniform(1 - cfg.contrast, 1 + cfg.contrast)
    s = rng.uniform(1 - cfg.saturation, 1 + cfg.saturation)
    theta = rng.uniform(-cfg.hue, cfg.hue) * 2 * math.pi
    g = rng.uniform(*cfg.gamma)
    chroma = np.eye(3)
    chroma[1:, 1:] = s * np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    color = _YIQ_TO_RGB @ chroma @ _RGB_TO_YIQ  # saturation scales the chroma plane, hue rotates it
    # x -> color @ (c * (b * x - 127.5) + 127.5): contrast pivots on mid-grey, not the
    # image mean, so the whole change is per pixel and equal parameters change
    # both eyes identically.
    affine = np.concatenate([c * b * color, (127.5 * (1 - c) * color.sum(1))[:, None]], 1)
    return _Photometric(g, affine.astype(np.float32))


def _apply_photometric(image: np.ndarray, params: _Photometric) -> np.ndarray:
    """uint8 or float (H, W, 3) 0–255 -> float32 (H, W, 3) 0–255: gamma, then the affine colour map."""
    if image.dtype == np.uint8:  # gamma as a 256-entry table: exact and fast
        x = cv2.LUT(image, np.float32(255.0) * (np.arange(256, dtype=np.float32) / 255.0) ** np.float32(params.gamma))
    else:
        x = np.float32(255.0) * (np.clip(image, 0, 255).astype(np.float32) / 255.0) ** np.float32(params.gamma)
    x = cv2.transform(x, params.affine)
    return np.clip(x, 0.0, 255.0, out=x)


def _spatial(left: np.ndarray, right: np.ndarray, target: np.ndarray, valid: np.ndarray, cfg: AugmentConfig,
             rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Scale/stretch both eyes and the label (exactly), jitter the right view vertically,
    erase rectangles of the right view (module doc). Shapes as :func:`augment_pair`'s inputs;
    the output size is the scaled one."""
    h, w = target.shape
    sy = 2.0 ** rng.uniform(*cfg.scale_log2)
    sx = sy * (2.0 ** rng.uniform(-cfg.stretch_log2, cfg.stretch_log2) if rng.random() < cfg.stretch_prob else 1.0)
    # Never smaller than the crop: a scaled-down pair would be mostly padding.
    if cfg.crop is not None:
        sy = max(sy, (cfg.crop[0] + 1) / h)
        sx = max(sx, (cfg.crop[1] + 1) / w)
    nh, nw = max(1, round(h * sy)), max(1, round(w * sx))
    fx = nw / w  # the exact x factor of the resize
    left = cv2.resize(left, (nw, nh), interpolation=cv2.INTER_LINEAR)
    right = cv2.resize(right, (nw, nh), interpolation=cv2.INTER_LINEAR)
    target = cv2.resize(target, (nw, nh), interpolation=cv2.INTER_NEAREST) * np.float32(fx)
    valid = cv2.resize(valid.astype(np.uint8), (nw, nh), interpolation=cv2.INTER_NEAREST) > 0
    if cfg.vjitter_px > 0 and rng.random() < cfg.vjitter_prob:
        dy = rng.uniform(-cfg.vjitter_px, cfg.vjitter_px)
        shift = np.float32([[1, 0, 0], [0, 1, dy]])
        right = cv2.warpAffine(right, shift, (nw, nh), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    if cfg.erase_max and rng.random() < cfg.erase_prob:
        right = right.copy()
        mean = right.reshape(-1, 3).mean(0)
        for _ in range(int(rng.integers(1, cfg.erase_max + 1))):
            eh, ew = int(rng.integers(nh // 16 + 1, nh // 4 + 2)), int(rng.integers(nw // 16 + 1, nw // 4 + 2))
            y0, x0 = int(rng.integers(0, max(1, nh - eh))), int(rng.integers(0, max(1, nw - ew)))
            right[y0 : y0 + eh, x0 : x0 + ew] = mean
    return left, right, target, valid


def _crop_window(size: int, crop: int, rng: np.random.Generator) -> int:
    return int(rng.integers(0, size - crop + 1)) if size > crop else 0


def _pad_to(a: np.ndarray, h: int, w: int, mode: str) -> np.ndarray:
    ph, pw = h - a.shape[0], w - a.shape[1]
    if ph <= 0 and pw <= 0:
        return a
    pad = [(0, max(ph, 0)), (0, max(pw, 0))] + [(0, 0)] * (a.ndim - 2)
    return np.pad(a, pad, mode="edge") if mode == "edge" else np.pad(a, pad, constant_values=0)


def augment_pair(
    left: np.ndarray,
    right: np.ndarray,
    target: np.ndarray,
    valid: np.ndarray,
    cfg: AugmentConfig,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Spatial changes (``cfg.spatial``, module doc), then a crop (the same window in
    both eyes, so disparities are unchanged), pad, optionally flip vertically, then
    photometric changes.

    Args:
        left, right: uint8 or float (H, W, 3) RGB 0–255.
        target: float32 (H, W) disparity, valid: bool (H, W).
    Returns:
        left, right float32 (h, w, 3); target float32 (h, w); valid bool (h, w),
        with (h, w) = ``cfg.crop`` or (H, W).
    """
    h, w = target.shape
    if left.shape[:2] != (h, w) or right.shape[:2] != (h, w) or valid.shape != (h, w):
        raise ValueError(f"pair shapes differ: {left.shape}, {right.shape}, {target.shape}, {valid.shape}")
    if cfg.spatial:
        left, right, target, valid = _spatial(left, right, target, valid, cfg, rng)
        h, w = target.shape
    ch, cw = cfg.crop if cfg.crop is not None else (h, w)
    y0, x0 = _crop_window(h, ch, rng), _crop_window(w, cw, rng)
    window = (slice(y0, y0 + ch), slice(x0, x0 + cw))
    left = _pad_to(left[window], ch, cw, "edge")
    right = _pad_to(right[window], ch, cw, "edge")
    target = _pad_to(target[window], ch, cw, "zero")
    valid = _pad_to(valid[window], ch, cw, "zero")
    if rng.random() < cfg.vflip_prob:
        left, right, target, valid = (np.ascontiguousarray(a[::-1]) for a in (left, right, target, valid))
    if cfg.photometric:
        params = _draw_photometric(cfg, rng)
        right_params = _draw_photometric(cfg, rng) if rng.random() < cfg.asymmetric_prob else params
        left, right = _apply_photometric(left, params), _apply_photometric(right, right_params)
    else:
        left, right = left.astype(np.float32), right.astype(np.float32)
    target = np.where(valid, target, np.float32(0.0)).astype(np.float32)
    return left, right, target, valid
