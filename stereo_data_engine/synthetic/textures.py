"""Procedural periodic textures and their mip chains, sampled trilinearly.

Textures are periodic tiles of ``TILE_TEXELS`` texels with box-filtered mip
maps; a lookup picks the level from the pixel footprint, so distant or grazing
surfaces do not alias and the two eyes see the same pattern.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np

from .scene import TILE_TEXELS, Texture

# cv2.remap refuses maps with a side >= 32767 (and stores coordinates in 16
# bits): scattered samples are wrapped into the tile and laid out in rows of
# this width.
_REMAP_ROW = 4096


@dataclass(frozen=True, eq=False)
class MipAtlas:
    """All mip levels of one periodic tile side by side in one float32 image
    (258, sum(size + 2), 3). Level L (size s = 256 / 2^L) occupies rows
    1..s and columns offset+1..offset+s, framed by a wrapped copy of its last
    row/column before and its first row/column after, so bilinear reads of
    any coordinate in [0, s] stay inside the level and wrap correctly."""

    image: np.ndarray
    col0: np.ndarray  # float32 (levels,): offset + 0.5, see _bilinear_atlas
    scales: np.ndarray  # float32 (levels,): 2^-L


@functools.lru_cache(maxsize=32)
def texture_atlas(tex: Texture) -> MipAtlas:
    """Periodic (256, 256, 3) tile of ``tex`` and its box-filtered mip chain
    down to 1x1 (each level the exact 2x2 mean of the previous, so it stays
    periodic), packed as a :class:`MipAtlas`."""
    rng = np.random.default_rng(np.random.SeedSequence([tex.seed, 0x7E1]))
    a, b = np.asarray(tex.color_a, np.float32), np.asarray(tex.color_b, np.float32)
    if tex.kind == "uniform":
        tile = np.broadcast_to(a, (TILE_TEXELS, TILE_TEXELS, 3)).copy()
    elif tex.kind == "stripes":
        phase = 2 * np.pi * (np.arange(TILE_TEXELS) + 0.5) / tex.period_texels
        # A soft square wave: strong edges every half period, nothing along v.
        s = 0.5 + 0.5 * np.clip(2.5 * np.sin(phase), -1, 1)
        row = a + (b - a) * s[:, None].astype(np.float32)
        tile = np.broadcast_to(row[None], (TILE_TEXELS, TILE_TEXELS, 3)).copy()
    else:
        m = _fractal_noise(rng, octaves=(4, 8, 16, 32, 64, 128))
        if tex.kind == "checker":
            j = np.arange(TILE_TEXELS) // (tex.period_texels // 2)
            sq = ((j[:, None] + j[None, :]) % 2).astype(np.float32)
            tile = a + (b - a) * sq[..., None]
            tile = tile * (1 + tex.noise_amp * (m[..., None] - 0.5))
        else:
            tile = a + (b - a) * m[..., None]
        # Independent per-channel variation so the texture is not one hue line.
        tint = np.stack([_fractal_noise(rng, octaves=(8, 32)) for _ in range(3)], axis=-1)
        tile = tile * (1 + 0.25 * (tint - 0.5))
    tile = np.clip(tile, 0.0, 1.0).astype(np.float32)
    mips = [tile]
    while mips[-1].shape[0] > 1:
        t = mips[-1]
        s = t.shape[0] // 2
        mips.append(t.reshape(s, 2, s, 2, 3).mean(axis=(1, 3), dtype=np.float32))
    image = np.zeros((TILE_TEXELS + 2, sum(m.shape[0] + 2 for m in mips), 3), np.float32)
    offsets = []
    col = 0
    for m in mips:
        size = m.shape[0]
        offsets.append(col)
        image[: size + 2, col : col + size + 2] = np.pad(m, ((1, 1), (1, 1), (0, 0)), mode="wrap")
        col += size + 2
    image.setflags(write=False)
    sizes = np.array([m.shape[0] for m in mips], np.float32)
    return MipAtlas(
        image=image,
        col0=np.array(offsets, np.float32) + np.float32(0.5),
        scales=(sizes / TILE_TEXELS).astype(np.float32),
    )


def _fractal_noise(rng: np.random.Generator, octaves: Iterable[int]) -> np.ndarray:
    """Sum of periodic value-noise octaves (lattice of ``c x c`` cells per
    tile, amplitude x0.8 per octave), stretched to [0, 1]; (256, 256)."""
    total = np.zeros((TILE_TEXELS, TILE_TEXELS), np.float64)
    for amp_exp, cells in enumerate(octaves):
        g = rng.random((cells, cells))
        pos = (np.arange(TILE_TEXELS) + 0.5) * cells / TILE_TEXELS
        i0 = np.floor(pos).astype(np.intp)
        fr = pos - i0
        fr = fr * fr * (3 - 2 * fr)  # smoothstep: C1 continuous at lattice points
        i0 %= cells
        i1 = (i0 + 1) % cells
        along_x = g[:, i0] * (1 - fr) + g[:, i1] * fr  # (cells, TILE)
        total += 0.8**amp_exp * (along_x[i0] * (1 - fr)[:, None] + along_x[i1] * fr[:, None])
    return ((total - total.min()) / max(np.ptp(total), 1e-12)).astype(np.float32)


def sample_atlas(atlas: MipAtlas, u: np.ndarray, v: np.ndarray, lod: np.ndarray) -> np.ndarray:
    """Trilinear lookup in a periodic mip chain. u, v: (N,) float32 texel
    coordinates of level 0 (texel j covers [j, j + 1)); lod: (N,) level;
    returns (N, 3) float32."""
    n_levels = atlas.scales.size
    lod = np.minimum(np.maximum(lod, np.float32(0)), np.float32(n_levels - 1))
    level = np.minimum(lod.astype(np.intp), n_levels - 2)
    frac = (lod - level)[:, None]
    # Wrap once into the level-0 tile [0, 256]; every level is a power-of-two
    # shrink of it (x - floor(x / s) * s: np.mod is several times slower).
    inv_tile = np.float32(1.0 / TILE_TEXELS)
    u0 = u - np.floor(u * inv_tile) * np.float32(TILE_TEXELS)
    v0 = v - np.floor(v * inv_tile) * np.float32(TILE_TEXELS)
    lo = _bilinear_atlas(atlas, u0, v0, level)
    hi = _bilinear_atlas(atlas, u0, v0, level + 1)
    lo += (hi - lo) * frac
    return lo


def _bilinear_atlas(atlas: MipAtlas, u0: np.ndarray, v0: np.ndarray, level: np.ndarray) -> np.ndarray:
    """Bilinear sample (N, 3) of mip ``level`` (N,) at wrapped level-0
    coordinates ``u0, v0`` in [0, 256]."""
    n = u0.size
    rows = max(1, -(-n // _REMAP_ROW))
    mx = np.empty(rows * _REMAP_ROW, np.float32)
    my = np.empty(rows * _REMAP_ROW, np.float32)
    mx[n:] = 0
    my[n:] = 0
    scale = atlas.scales[level]
    # Level texel j is atlas column offset + 1 + j, its centre at + 0.5: the
    # remap coordinate of level-0 position u0 is u0 * scale - 0.5 + offset + 1.
    np.multiply(u0, scale, out=mx[:n])
    mx[:n] += atlas.col0[level]
    np.multiply(v0, scale, out=my[:n])
    my[:n] += np.float32(0.5)
    out = cv2.remap(atlas.image, mx.reshape(rows, -1), my.reshape(rows, -1), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, 3)[:n]
