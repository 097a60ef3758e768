"""The cost filter: an hourglass of 3D blocks, each built from its :class:`BlockSpec`.

Every block has the same call signature, ``block(x, guide) -> y`` with
``x`` (B, C_in, D, H, W), ``guide`` the left image feature (B, C_s, H, W) at the
block's input resolution (only ``excite`` reads it), and ``y`` (B, C_out, D', H', W').

Skip connections are wiring of :class:`CostFilter`, not part of any block: the
filter remembers the *input* of every ``down`` block and adds it to the *output*
of the matching ``up`` block (last in, first out, like brackets). A block
therefore sees only its own input, and any block can be replaced by a spec with
the same signature ``(in_channels, out_channels, resample)`` without touching
the others — what the blockwise search needs.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from .config import BlockSpec, block_levels


def conv3d_bn_relu(cin: int, cout: int, kernel, stride=1) -> nn.Sequential:
    kernel = (kernel,) * 3 if isinstance(kernel, int) else tuple(kernel)
    padding = tuple(k // 2 for k in kernel)
    return nn.Sequential(
        nn.Conv3d(cin, cout, kernel, stride, padding, bias=False), nn.BatchNorm3d(cout), nn.ReLU(inplace=True)
    )


def _upsample(x: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, scale_factor=2.0, mode="trilinear", align_corners=False)


class Conv3dBlock(nn.Module):
    """K×K×K convolution (two when ``mid_channels`` is set); ``up`` = trilinear ×2 first."""

    def __init__(self, spec: BlockSpec) -> None:
        super().__init__()
        self.spec = spec
        stride = 2 if spec.resample == "down" else 1
        if spec.mid_channels:
            self.body = nn.Sequential(
                conv3d_bn_relu(spec.in_channels, spec.mid_channels, spec.kernel, stride),
                conv3d_bn_relu(spec.mid_channels, spec.out_channels, spec.kernel),
            )
        else:
            self.body = conv3d_bn_relu(spec.in_channels, spec.out_channels, spec.kernel, stride)

    def forward(self, x: torch.Tensor, guide: torch.Tensor | None = None) -> torch.Tensor:
        return self.body(_upsample(x) if self.spec.resample == "up" else x)


class APCBlock(nn.Module):
    """Axial-planar convolution: spatial K×K×1, then disparity 1×1×Kd (Kd = ``disp_kernel``).

    Far cheaper than a full K×K×Kd kernel, so a long disparity kernel (17 in the
    teacher) becomes affordable.
    """

    def __init__(self, spec: BlockSpec) -> None:
        super().__init__()
        self.spec = spec
        s = 2 if spec.resample == "down" else 1
        mid = spec.mid_channels or spec.out_channels
        self.spatial = conv3d_bn_relu(spec.in_channels, mid, (1, spec.kernel, spec.kernel), (1, s, s))
        self.disparity = conv3d_bn_relu(mid, spec.out_channels, (spec.disp_kernel, 1, 1), (s, 1, 1))

    def forward(self, x: torch.Tensor, guide: torch.Tensor | None = None) -> torch.Tensor:
        return self.disparity(self.spatial(_upsample(x) if self.spec.resample == "up" else x))


class Deconv3dBlock(nn.Module):
    """Transposed 3D convolution; with ``up`` it doubles D, H, W exactly for any kernel."""

    def __init__(self, spec: BlockSpec) -> None:
        super().__init__()
        self.spec = spec
        k = spec.kernel
        if spec.resample == "up":
            p = (k - 1) // 2
            # output = 2 * input exactly: (n - 1)·2 - 2p + k + output_padding = 2n.
            conv = nn.ConvTranspose3d(
                spec.in_channels, spec.out_channels, k, 2, p, output_padding=2 + 2 * p - k, bias=False
            )
        else:
            conv = nn.ConvTranspose3d(spec.in_channels, spec.out_channels, k, 1, k // 2, bias=False)
        self.body = nn.Sequential(conv, nn.BatchNorm3d(spec.out_channels), nn.ReLU(inplace=True))

    def forward(self, x: torch.Tensor, guide: torch.Tensor | None = None) -> torch.Tensor:
        return self.body(x)


class Res3dBlock(nn.Module):
    """Two K×K×K convolutions with a residual (1×1×1 projection when the signature needs it)."""

    def __init__(self, spec: BlockSpec) -> None:
        super().__init__()
        self.spec = spec
        stride = 2 if spec.resample == "down" else 1
        mid = spec.mid_channels or spec.out_channels
        self.conv1 = conv3d_bn_relu(spec.in_channels, mid, spec.kernel, stride)
        self.conv2 = nn.Sequential(
            nn.Conv3d(mid, spec.out_channels, spec.kernel, 1, spec.kernel // 2, bias=False),
            nn.BatchNorm3d(spec.out_channels),
        )
        if spec.in_channels == spec.out_channels and spec.resample == "none":
            self.shortcut = nn.Identity()
        else:
            self.shortcut = nn.Sequential(
                nn.Conv3d(spec.in_channels, spec.out_channels, 1, stride, bias=False), nn.BatchNorm3d(spec.out_channels)
            )

    def forward(self, x: torch.Tensor, guide: torch.Tensor | None = None) -> torch.Tensor:
        if self.spec.resample == "up":
            x = _upsample(x)
        return F.relu(self.conv2(self.conv1(x)) + self.shortcut(x))


class ExciteBlock(nn.Module):
    """Feature-guided excitation: the left image feature gates the volume's channels.

    ``y = proj(x) * sigmoid(gate(guide))`` with the gate (B, C_out, 1, H, W) shared
    over disparities — image edges tell the volume where to sharpen.
    """

    def __init__(self, spec: BlockSpec, guide_channels: int) -> None:
        super().__init__()
        if guide_channels < 1:
            raise ValueError("an excite block needs the image feature width at its level (guide_channels)")
        self.spec = spec
        mid = spec.mid_channels or max(guide_channels // 2, 1)
        same = spec.in_channels == spec.out_channels
        self.proj = nn.Identity() if same else conv3d_bn_relu(spec.in_channels, spec.out_channels, 1)
        self.gate = nn.Sequential(
            nn.Conv2d(guide_channels, mid, 1, bias=False),
            nn.BatchNorm2d(mid),
            nn.ReLU(inplace=True),
            nn.Conv2d(mid, spec.out_channels, 1),
        )

    def forward(self, x: torch.Tensor, guide: torch.Tensor | None = None) -> torch.Tensor:
        if guide is None or guide.shape[-2:] != x.shape[-2:]:
            raise ValueError(f"excite needs a guide feature of spatial size {tuple(x.shape[-2:])}")
        return self.proj(x) * torch.sigmoid(self.gate(guide)).unsqueeze(2)


def _sinusoid(length: int, dim: int, like: torch.Tensor) -> torch.Tensor:
    """(length, dim) sinusoidal encoding of the disparity index; works for any D."""
    pos = torch.arange(length, device=like.device, dtype=like.dtype)[:, None]
    freq = torch.exp(torch.arange(0, dim, 2, device=like.device, dtype=like.dtype) * (-math.log(10000.0) / dim))
    return torch.stack([torch.sin(pos * freq), torch.cos(pos * freq)], -1).flatten(1)


class _AttentionLayer(nn.Module):
    """Pre-norm self-attention + feed-forward on (N, D, C) sequences."""

    def __init__(self, dim: int, heads: int, ffn_ratio: int) -> None:
        super().__init__()
        self.heads = heads
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.qkv, self.proj = nn.Linear(dim, 3 * dim), nn.Linear(dim, dim)
        self.ffn = nn.Sequential(nn.Linear(dim, ffn_ratio * dim), nn.GELU(), nn.Linear(ffn_ratio * dim, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, d, c = x.shape
        q, k, v = self.qkv(self.norm1(x)).view(n, d, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        x = x + self.proj(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(n, d, c))
        return x + self.ffn(self.norm2(x))


class DispTransformerBlock(nn.Module):
    """Attention along the disparity axis, independently at every pixel.

    Placed at the hourglass bottleneck (1/16), where D is small (12 bins for a
    max disparity of 192), so the whole disparity range is one short sequence.
    """

    def __init__(self, spec: BlockSpec) -> None:
        super().__init__()
        self.spec = spec
        self.layers = nn.ModuleList(
            _AttentionLayer(spec.in_channels, spec.heads, spec.ffn_ratio) for _ in range(spec.layers)
        )

    def forward(self, x: torch.Tensor, guide: torch.Tensor | None = None) -> torch.Tensor:
        b, c, d, h, w = x.shape
        seq = x.permute(0, 3, 4, 2, 1).reshape(b * h * w, d, c) + _sinusoid(d, c, x)
        for layer in self.layers:
            seq = layer(seq)
        return seq.view(b, h, w, d, c).permute(0, 4, 3, 1, 2)


BLOCKS = {
    "conv3d": Conv3dBlock,
    "apc": APCBlock,
    "deconv3d": Deconv3dBlock,
    "res3d": Res3dBlock,
    "excite": ExciteBlock,
    "disp_transformer": DispTransformerBlock,
}


def build_block(spec: BlockSpec, guide_channels: int = 0) -> nn.Module:
    """The module for ``spec``; ``guide_channels`` is the image feature width at the
    block's input level (used by ``excite`` only)."""
    if spec.kind == "excite":
        return ExciteBlock(spec, guide_channels)
    return BLOCKS[spec.kind](spec)


class BlockIO(NamedTuple):
    """One block's tensors in a pass: the next block's input is ``output + skip``
    (``skip`` is None except after an ``up`` block)."""

    input: torch.Tensor
    output: torch.Tensor
    skip: torch.Tensor | None


class CostFilter(nn.Module):
    """Hourglass of blocks; ``blocks[i]`` may be swapped with :meth:`replace_block`.

    Args:
        specs: the blocks in order (see :func:`stereo_data_engine.student.config.block_levels` for the rules).
        guide_channels: image feature widths at 1/4, 1/8, 1/16, 1/32.
    """

    def __init__(self, specs: Sequence[BlockSpec], guide_channels: Sequence[int]) -> None:
        super().__init__()
        self.levels = block_levels(tuple(specs))  # input level of each block
        self.guide_channels = tuple(guide_channels)
        self.blocks = nn.ModuleList(build_block(s, self.guide_channels[l]) for s, l in zip(specs, self.levels))

    @property
    def specs(self) -> tuple[BlockSpec, ...]:
        return tuple(block.spec for block in self.blocks)

    def forward(
        self, volume: torch.Tensor, guides: Sequence[torch.Tensor], return_intermediates: bool = False
    ) -> torch.Tensor | tuple[torch.Tensor, list[BlockIO]]:
        """(B, C0, D, H, W) volume, guides [(B, c_s, H/2^l, W/2^l)] -> (B, C_last, D, H, W).

        With ``return_intermediates`` also the list of every block's :class:`BlockIO`.
        """
        x, pending, trace = volume, [], []
        for block, level in zip(self.blocks, self.levels):
            if block.spec.resample == "down":
                pending.append(x)
            y = block(x, guides[level])
            skip = pending.pop() if block.spec.resample == "up" else None
            if return_intermediates:
                trace.append(BlockIO(x, y, skip))
            x = y if skip is None else y + skip
        return (x, trace) if return_intermediates else x

    def run_block(self, index: int, x: torch.Tensor, guides: Sequence[torch.Tensor]) -> torch.Tensor:
        """Block ``index`` alone on its input (no skip added): ``BlockIO.output``."""
        return self.blocks[index](x, guides[self.levels[index]])

    def replace_block(self, index: int, spec: BlockSpec) -> nn.Module:
        """Put a block built from ``spec`` at ``index``; returns the old block.

        The new block is on the old one's device and dtype; its signature must match.
        """
        old = self.blocks[index]
        if spec.signature != old.spec.signature:
            raise ValueError(
                f"block {index}: a replacement must keep (in, out, resample) = {old.spec.signature}, "
                f"got {spec.signature}"
            )
        new = build_block(spec, self.guide_channels[self.levels[index]])
        ref = next(old.parameters(), None)
        if ref is not None:
            new = new.to(device=ref.device, dtype=ref.dtype)
        new.train(old.training)
        self.blocks[index] = new
        return old
