"""Cost volumes at 1/4 resolution, as pure functions.

Sign convention (the project's, positive disparity): bin ``d`` of a volume
compares left pixel ``x`` with right pixel ``x - d``; where ``x - d < 0`` the
entry is 0.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _check_pair(left: torch.Tensor, right: torch.Tensor, num_disparities: int) -> None:
    if left.ndim != 4 or left.shape != right.shape:
        raise ValueError(f"left and right must be (B, C, H, W) of equal shape, got {left.shape} and {right.shape}")
    if num_disparities < 1:
        raise ValueError(f"num_disparities must be >= 1, got {num_disparities}")


def groupwise_correlation(
    left: torch.Tensor, right: torch.Tensor, num_disparities: int, groups: int
) -> torch.Tensor:
    """Group-wise correlation of L2-normalised features.

    The C channels are split into ``groups`` groups of C/G channels; each group's
    sub-vector is L2-normalised, so every entry is a cosine similarity in [-1, 1].

    Args:
        left, right: (B, C, H, W), C divisible by ``groups``.
    Returns:
        (B, G, D, H, W) with D = ``num_disparities``:
        ``out[b, g, d, y, x] = <l̂_g(y, x), r̂_g(y, x - d)>``.
    """
    _check_pair(left, right, num_disparities)
    b, c, h, w = left.shape
    if c % groups:
        raise ValueError(f"channels ({c}) must be divisible by groups ({groups})")
    left = F.normalize(left.view(b, groups, c // groups, h, w), dim=2)
    right = F.normalize(right.view(b, groups, c // groups, h, w), dim=2)
    volume = left.new_zeros(b, groups, num_disparities, h, w)
    for d in range(min(num_disparities, w)):
        volume[:, :, d, :, d:] = (left[..., d:] * right[..., : w - d]).sum(2)
    return volume


def concat_volume(left: torch.Tensor, right: torch.Tensor, num_disparities: int) -> torch.Tensor:
    """Concatenation volume: ``out[:, :C, d, y, x] = left(y, x)``, ``out[:, C:, d, y, x] = right(y, x - d)``.

    Args:
        left, right: (B, C, H, W), typically projected to a few channels first.
    Returns:
        (B, 2C, D, H, W), zero where ``x < d``.
    """
    _check_pair(left, right, num_disparities)
    b, c, h, w = left.shape
    volume = left.new_zeros(b, 2 * c, num_disparities, h, w)
    for d in range(min(num_disparities, w)):
        volume[:, :c, d, :, d:] = left[..., d:]
        volume[:, c:, d, :, d:] = right[..., : w - d]
    return volume
