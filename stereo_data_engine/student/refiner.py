"""Initial disparity and its iterative refinement at 1/4 resolution.

Pure functions (soft-argmin, volume lookup, convex upsampling) plus the update
block: motion encoder -> ConvGRU -> disparity and upsampling-mask heads.
Disparities here are in pixels of the 1/4-resolution grid; the model scales
them by 4 when upsampling.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .config import RefinerConfig

UPSAMPLE = 4  # the refiner runs at 1/4 resolution


def soft_argmin(cost: torch.Tensor) -> torch.Tensor:
    """Expected disparity under softmax(cost) over the disparity axis.

    Args:
        cost: (B, D, H, W) logits, higher = more likely.
    Returns:
        (B, 1, H, W) in [0, D - 1].
    """
    prob = cost.softmax(dim=1)
    bins = torch.arange(cost.shape[1], device=cost.device, dtype=cost.dtype).view(1, -1, 1, 1)
    return (prob * bins).sum(1, keepdim=True)


def disparity_pyramid(volume: torch.Tensor, levels: int) -> list[torch.Tensor]:
    """``levels`` volumes (B, C, D / 2^l, H, W), averaged over pairs of disparity bins."""
    pyramid = [volume]
    for _ in range(levels - 1):
        pyramid.append(F.avg_pool3d(pyramid[-1], (2, 1, 1), (2, 1, 1)))
    return pyramid


def sample_window(volume: torch.Tensor, start: torch.Tensor, size: int) -> torch.Tensor:
    """Linear interpolation of a volume at ``start + 0, 1, .., size - 1`` along its disparity axis.

    The window shares one fractional part, so ``size + 1`` integer bins are
    gathered once and blended. Bins outside [0, D - 1] read 0.

    Args:
        volume: (B, C, D, H, W).
        start: (B, 1, H, W) fractional disparity bin of the window's first entry.
    Returns:
        (B, C, size, H, W).
    """
    b, c, d, h, w = volume.shape
    lower = start.floor()
    frac = (start - lower).unsqueeze(1)  # (B, 1, 1, H, W)
    index = lower.long() + torch.arange(size + 1, device=start.device).view(1, -1, 1, 1)
    inside = ((index >= 0) & (index < d)).unsqueeze(1).to(volume.dtype)
    window = volume.gather(2, index.clamp(0, d - 1).unsqueeze(1).expand(b, c, size + 1, h, w)) * inside
    return window[:, :, :-1] * (1 - frac) + window[:, :, 1:] * frac


def lookup(pyramid: list[torch.Tensor], disparity: torch.Tensor, radius: int) -> torch.Tensor:
    """Volume values at ``disparity + [-radius .. radius]`` on every pyramid level.

    Args:
        pyramid: from :func:`disparity_pyramid`, level l is (B, C, D / 2^l, H, W).
        disparity: (B, 1, H, W) in bins of level 0.
    Returns:
        (B, levels * C * (2 * radius + 1), H, W).
    """
    size = 2 * radius + 1
    out = [sample_window(vol, disparity / 2**level - radius, size).flatten(1, 2) for level, vol in enumerate(pyramid)]
    return torch.cat(out, 1)


def convex_upsample(field: torch.Tensor, mask: torch.Tensor, factor: int = UPSAMPLE) -> torch.Tensor:
    """RAFT's convex upsampling: each fine pixel is a convex combination of the 3×3
    coarse neighbours, with weights softmax(mask).

    Args:
        field: (B, C, H, W); values are *not* rescaled (multiply a disparity by
            ``factor`` yourself).
        mask: (B, 9 * factor², H, W) logits.
    Returns:
        (B, C, factor·H, factor·W).
    """
    b, c, h, w = field.shape
    weights = mask.view(b, 1, 9, factor, factor, h, w).softmax(dim=2)
    # Replicate padding: a border pixel never mixes in an invented zero.
    patches = F.unfold(F.pad(field, (1, 1, 1, 1), mode="replicate"), 3).view(b, c, 9, 1, 1, h, w)
    up = (weights * patches).sum(2)  # (B, C, f, f, H, W)
    return up.permute(0, 1, 4, 2, 5, 3).reshape(b, c, factor * h, factor * w)


class MotionEncoder(nn.Module):
    """(looked-up volume, disparity) -> (B, motion + 1, H, W) GRU input."""

    def __init__(self, corr_channels: int, cfg: RefinerConfig) -> None:
        super().__init__()
        (c1, c2), (d1, d2) = cfg.corr_widths, cfg.disp_widths
        self.corr1 = nn.Conv2d(corr_channels, c1, 1)  # input width fixed by the volume (not prunable)
        self.corr2 = nn.Conv2d(c1, c2, 3, padding=1)
        self.disp1 = nn.Conv2d(1, d1, 7, padding=3)
        self.disp2 = nn.Conv2d(d1, d2, 3, padding=1)
        self.out = nn.Conv2d(c2 + d2, cfg.motion, 3, padding=1)

    def forward(self, corr: torch.Tensor, disparity: torch.Tensor) -> torch.Tensor:
        c = F.relu(self.corr2(F.relu(self.corr1(corr))))
        d = F.relu(self.disp2(F.relu(self.disp1(disparity))))
        return torch.cat([F.relu(self.out(torch.cat([c, d], 1))), disparity], 1)


class ConvGRU(nn.Module):
    """3×3 convolutional GRU; the context adds constant biases ``cz, cr, cq`` to its gates."""

    def __init__(self, hidden: int, input_channels: int) -> None:
        super().__init__()
        self.convz = nn.Conv2d(hidden + input_channels, hidden, 3, padding=1)
        self.convr = nn.Conv2d(hidden + input_channels, hidden, 3, padding=1)
        self.convq = nn.Conv2d(hidden + input_channels, hidden, 3, padding=1)

    def forward(self, h: torch.Tensor, x: torch.Tensor, cz, cr, cq) -> torch.Tensor:
        hx = torch.cat([h, x], 1)
        z = torch.sigmoid(self.convz(hx) + cz)
        r = torch.sigmoid(self.convr(hx) + cr)
        q = torch.tanh(self.convq(torch.cat([r * h, x], 1)) + cq)
        return (1 - z) * h + z * q


class UpdateBlock(nn.Module):
    """One refinement step at 1/4 resolution.

    ``forward(h, gates, corr, disparity)`` with h (B, hidden, H, W), gates from
    :meth:`context_gates`, corr (B, corr_channels, H, W), disparity (B, 1, H, W)
    returns ``(h, delta, mask)``: the new hidden state, the disparity update
    (B, 1, H, W), and the convex-upsampling logits (B, 9·16, H, W).
    """

    def __init__(self, corr_channels: int, cfg: RefinerConfig) -> None:
        super().__init__()
        # Separate convolutions rather than one split in three: each output channel then
        # maps to one hidden channel, which keeps a pruning dependency graph simple.
        self.context_z, self.context_r, self.context_q = (
            nn.Conv2d(cfg.context, cfg.hidden, 3, padding=1) for _ in range(3)
        )
        self.encoder = MotionEncoder(corr_channels, cfg)
        self.gru = ConvGRU(cfg.hidden, cfg.motion + 1)
        self.disp_head = nn.Sequential(
            nn.Conv2d(cfg.hidden, cfg.disp_head, 3, padding=1),
            nn.ReLU(True),
            nn.Conv2d(cfg.disp_head, 1, 3, padding=1),
        )
        self.mask_head = nn.Sequential(
            nn.Conv2d(cfg.hidden, cfg.mask_head, 3, padding=1),
            nn.ReLU(True),
            nn.Conv2d(cfg.mask_head, 9 * UPSAMPLE**2, 1),
        )

    def context_gates(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Computed once per image pair: the GRU gate biases (cz, cr, cq)."""
        return self.context_z(context), self.context_r(context), self.context_q(context)

    def mask(self, h: torch.Tensor) -> torch.Tensor:
        # Scaled down as in RAFT: keeps the softmax soft at initialisation.
        return 0.25 * self.mask_head(h)

    def forward(self, h, gates, corr, disparity):
        h = self.gru(h, self.encoder(corr, disparity), *gates)
        return h, self.disp_head(h), self.mask(h)
