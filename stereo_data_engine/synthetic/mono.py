"""Simulated monocular prediction: affine-invariant inverse depth built from the true depth."""

from __future__ import annotations

import numpy as np

# Relative amplitude of the smooth multiplicative noise of the simulated mono
# prediction: |mono - (s / Z + t)| <= MONO_NOISE_REL * s / Z.
MONO_NOISE_REL = 0.01


def mono_inverse_depth(
    depth: np.ndarray, scale: float, shift: float, *, noise_seed: int, noise_rel: float = MONO_NOISE_REL
) -> np.ndarray:
    """A simulated affine-invariant inverse-depth prediction (like Depth
    Anything V2 relative) of the left view: float32 (H, W),

        ``scale * (1 / Z) * (1 + noise_rel * n(x, y)) + shift``,

    where ``n`` is a smooth field in [-1, 1] (three low-frequency plane waves,
    well under two cycles per image, from ``noise_seed``). In the sky
    ``1 / Z = 0``, so the value there is exactly ``shift`` (the far end of the
    range, as relative models output).

    It is built from the true depth, so it does not see the caption: a burned-in
    subtitle carries no monocular depth cue of its own and mono models mostly
    paint it onto the surface behind it, like a poster. This is the case the
    normal filter exists for — teacher and mono disagree at the caption — and
    the one that makes the demo a test of the filter rather than of the mono
    model. The textureless and striped surfaces are also shaped correctly (mono
    needs no correspondences), while the stereo teacher fails there.

    depth: float32 (H, W), ``inf`` in the sky.
    """
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    h, w = depth.shape
    rng = np.random.default_rng(np.random.SeedSequence([noise_seed, 0x3D0]))
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    field_ = np.zeros((h, w))
    waves = 3
    for _ in range(waves):
        fx, fy = rng.uniform(-1.5, 1.5, 2)
        field_ += np.sin(2 * np.pi * (fx * xx / w + fy * yy / h) + rng.uniform(0, 2 * np.pi))
    field_ /= waves  # |n| <= 1
    inv = 1.0 / depth.astype(np.float64)  # 0 in the sky
    return (scale * inv * (1.0 + noise_rel * field_) + shift).astype(np.float32)
