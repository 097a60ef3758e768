"""The real-time student: features -> volume -> cost filter -> soft-argmin -> ConvGRU.

``StudentStereo(config)(left, right)`` takes (B, 3, H, W) float images in 0–255
RGB of any size and returns positive disparities in pixels of the input.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from .config import BlockSpec, StudentConfig
from .cost_filter import CostFilter
from .features import ContextNetwork, FeatureNetwork
from .refiner import UPSAMPLE, UpdateBlock, convex_upsample, disparity_pyramid, lookup, soft_argmin
from .volume import concat_volume, groupwise_correlation

PAD_MULTIPLE = 32  # the coarsest feature is at 1/32
FEATURE_STRIDES = (4, 8, 16, 32)


class StereoOutput(NamedTuple):
    """Disparities are (B, 1, H, W) in pixels of the input, positive (``x_left - x_right``).

    ``features``: only with ``return_features=True``: stride -> (2B, C_s, H'/s, W'/s),
    left images first then right, at the padded size H' = ceil(H/32)·32 (likewise W').
    """

    init_disparity: torch.Tensor
    disparities: list[torch.Tensor]
    features: dict[int, torch.Tensor] | None = None

    @property
    def disparity(self) -> torch.Tensor:
        """The final estimate."""
        return self.disparities[-1] if self.disparities else self.init_disparity


def pad_to_multiple(x: torch.Tensor, multiple: int = PAD_MULTIPLE) -> tuple[torch.Tensor, tuple[int, int]]:
    """Replicate-pad the bottom and right of (B, C, H, W) to multiples; returns (padded, (H, W))."""
    h, w = x.shape[-2:]
    ph, pw = -h % multiple, -w % multiple
    # Padding only bottom/right leaves every original pixel's x and so its disparity unchanged.
    return (F.pad(x, (0, pw, 0, ph), mode="replicate") if ph or pw else x), (h, w)


def unpad(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    return x[..., : size[0], : size[1]]


class StudentStereo(nn.Module):
    def __init__(self, config: StudentConfig) -> None:
        super().__init__()
        self.config = config
        c4 = config.feature_channels[0]
        r = config.refiner
        self.register_buffer("mean", torch.tensor(config.mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(config.std).view(1, 3, 1, 1), persistent=False)
        self.features = FeatureNetwork(config)
        self.concat_proj = nn.Conv2d(c4, config.concat_channels, 1)
        self.cost_filter = CostFilter(config.cost_filter, config.feature_channels)
        self.classifier = nn.Conv3d(config.cost_filter[-1].out_channels, 1, 3, padding=1)
        self.context = ContextNetwork(c4, r)
        # The refiner reads the filtered cost (1 channel) and the raw correlation (G channels).
        self.corr_channels = r.corr_levels * (1 + config.groups) * (2 * r.corr_radius + 1)
        self.update = UpdateBlock(self.corr_channels, r)

    def replace_cost_block(self, index: int, spec: BlockSpec) -> nn.Module:
        """Swap cost-filter block ``index`` and record it in ``self.config``; returns the old block."""
        old = self.cost_filter.replace_block(index, spec)
        self.config = dataclasses.replace(self.config, cost_filter=self.cost_filter.specs)
        return old

    def forward(
        self, left: torch.Tensor, right: torch.Tensor, iters: int | None = None, return_features: bool = False
    ) -> StereoOutput:
        """left, right: (B, 3, H, W) float 0–255 RGB -> :class:`StereoOutput` at (B, 1, H, W).

        ``iters`` defaults to ``config.refiner.iterations``; 0 gives the initial disparity only.
        """
        if left.ndim != 4 or left.shape[1] != 3 or left.shape != right.shape:
            raise ValueError(f"expected two (B, 3, H, W) images of equal shape, got {left.shape}, {right.shape}")
        iters = self.config.refiner.iterations if iters is None else iters
        b = left.shape[0]
        images, size = pad_to_multiple(torch.cat([left, right], 0))
        feats = self.features((images - self.mean) / self.std)  # both eyes in one batch
        fl, fr = feats[0][:b], feats[0][b:]

        d4 = self.config.num_disparities
        gwc = groupwise_correlation(fl, fr, d4, self.config.groups)
        cat = concat_volume(self.concat_proj(fl), self.concat_proj(fr), d4)
        filtered = self.cost_filter(torch.cat([gwc, cat], 1), [f[:b] for f in feats])
        cost = self.classifier(filtered)  # (B, 1, D, H/4, W/4)
        disp = soft_argmin(cost.squeeze(1))
        pyramid = disparity_pyramid(torch.cat([cost, gwc], 1), self.config.refiner.corr_levels)

        h, context = self.context(fl)
        gates = self.update.context_gates(context)
        init = convex_upsample(disp * UPSAMPLE, self.update.mask(h))
        disparities = []
        for _ in range(iters):
            # As in RAFT: each step starts from a detached estimate; only the step is learned.
            disp = disp.detach().clamp(min=0)
            h, delta, mask = self.update(h, gates, lookup(pyramid, disp, self.config.refiner.corr_radius), disp)
            disp = disp + delta
            disparities.append(self._finish(convex_upsample(disp * UPSAMPLE, mask), size))

        features = dict(zip(FEATURE_STRIDES, feats)) if return_features else None
        return StereoOutput(self._finish(init, size), disparities, features)

    def _finish(self, disparity: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        disparity = unpad(disparity, size)
        # Clamped at inference only: in training a hard clamp would zero the gradient
        # that pushes a negative prediction back up.
        return disparity if self.training else disparity.clamp(min=0)
