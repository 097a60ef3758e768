"""Real-looking stereo test scenes with exact ground truth, built on the fly.

Natural textures (1/f fractal noise, wood grain, foliage, low-contrast
plaster) on planar layers, flat grey surfaces (a ceiling, a wall), and
independent camera noise in each view, so a matcher sees what a camera gives
it: a flat surface carries only noise that differs between the two eyes.

A scene is a stack of :class:`Layer` s, each a plane in disparity
``d(x, y) = d0 + dx * x + dy * y`` (left-view pixels) with its own texture and
support rectangle (left-view pixels, the plane's extent). Both views are
rendered exactly: the left pixel ``x`` of a layer shows texel ``x``; the right
pixel ``x_r`` shows texel ``x_l`` with ``x_l - d(x_l, y) = x_r``. At every
pixel the nearest layer (largest disparity) wins, in each view separately,
so occlusions are real.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

# ------------------------------------------------------------------ textures


def fractal_texture(h: int, w: int, *, seed: int, beta: float = 2.0, contrast: float = 1.0,
                    mean: float = 0.5, color: tuple[float, float, float] = (1.0, 0.95, 0.85)) -> np.ndarray:
    """1/f^beta noise (power spectrum; beta = 2 is the natural-image average),
    rescaled so its 1st..99th percentile spans ``contrast`` around ``mean``;
    float32 (h, w, 3) in [0, 1]."""
    rng = np.random.default_rng(seed)
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    f = np.sqrt(fx**2 + fy**2)
    f[0, 0] = 1.0
    amp = f ** (-beta / 2)
    amp[0, 0] = 0.0
    amp[f > 0.45] = 0.0  # nothing above ~Nyquist: a lens blurs
    spec = amp * (rng.standard_normal(amp.shape) + 1j * rng.standard_normal(amp.shape))
    g = np.fft.irfft2(spec, s=(h, w))
    lo, hi = np.percentile(g, [1, 99])
    g = (g - (lo + hi) / 2) / max(hi - lo, 1e-9) * contrast + mean
    tint = np.asarray(color, np.float32)[None, None, :]
    return np.clip(g[..., None] * tint, 0, 1).astype(np.float32)


def wood_texture(h: int, w: int, *, seed: int) -> np.ndarray:
    """Wood grain: growth rings around a far-off centre, bent by fractal
    turbulence, in brown tones; float32 (h, w, 3)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    cx, cy = -3.0 * w, h * rng.uniform(0.3, 0.7)
    turb = fractal_texture(h, w, seed=seed + 1, beta=2.5)[..., 0] - 0.5
    r = np.sqrt((xx - cx) ** 2 + ((yy - cy) * 6.0) ** 2) / 6.0 + 25.0 * turb
    rings = 0.5 + 0.5 * np.sin(2 * np.pi * r / 9.0) ** 3
    fine = fractal_texture(h, w, seed=seed + 2, beta=1.5, contrast=0.25)[..., 0] - 0.5
    v = np.clip(0.35 + 0.35 * rings + fine, 0, 1)
    brown = np.array([0.75, 0.5, 0.3], np.float32)
    return np.clip(v[..., None] * brown[None, None] + 0.1, 0, 1).astype(np.float32)


def foliage_texture(h: int, w: int, *, seed: int) -> np.ndarray:
    """Foliage: thousands of overlapping leaf-shaped ellipses in greens over
    dark gaps, slightly blurred; float32 (h, w, 3)."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.float32)
    img[:] = (0.05, 0.09, 0.04)
    n = int(h * w / 40)
    for _ in range(n):
        cx, cy = int(rng.integers(0, w)), int(rng.integers(0, h))
        a, b = int(rng.integers(3, 9)), int(rng.integers(2, 4))
        ang = float(rng.uniform(0, 180))
        g = rng.uniform(0.25, 0.75)
        col = (g * rng.uniform(0.3, 0.6), g, g * rng.uniform(0.15, 0.4))
        cv2.ellipse(img, (cx, cy), (a, b), ang, 0, 360, col, -1, lineType=cv2.LINE_AA)
    return cv2.GaussianBlur(img, (0, 0), 0.7)


def plaster_texture(h: int, w: int, *, seed: int, contrast: float = 0.08) -> np.ndarray:
    """A painted wall: low-contrast fractal relief (``contrast`` of full
    scale, 0.08 ~ 20 grey levels 1st..99th percentile), off-white;
    float32 (h, w, 3)."""
    return fractal_texture(h, w, seed=seed, beta=2.2, contrast=contrast, mean=0.7, color=(1.0, 0.97, 0.92))


def flat_texture(h: int, w: int, *, grey: float = 0.55) -> np.ndarray:
    """A flat surface (ceiling, wall, overcast sky): one grey; float32 (h, w, 3)."""
    return np.full((h, w, 3), grey, np.float32)


TEXTURES = {
    "fractal": lambda h, w, seed: fractal_texture(h, w, seed=seed),
    "wood": lambda h, w, seed: wood_texture(h, w, seed=seed),
    "foliage": lambda h, w, seed: foliage_texture(h, w, seed=seed),
    "plaster": lambda h, w, seed: plaster_texture(h, w, seed=seed),
}

# -------------------------------------------------------------------- scenes


@dataclass(frozen=True)
class Layer:
    """A textured plane ``d = d0 + dx * x + dy * y`` (left-view px) over the
    left-view rectangle ``box = (x0, y0, x1, y1)`` (None: the whole frame).
    ``texture``: float32 (H, W + margin, 3) image in [0, 1]; texel ``(x, y)``
    is what the left view shows at ``(x, y)`` (texel columns beyond ``W``
    give the right view its content near the left border)."""

    texture: np.ndarray
    d0: float
    dx: float = 0.0
    dy: float = 0.0
    box: tuple[int, int, int, int] | None = None
    flat: bool = False  # a textureless surface (for tests that locate it)


@dataclass(frozen=True)
class StereoScene:
    """left, right: uint8 (H, W, 3) RGB with camera noise; disparity: float32
    (H, W) true left-view disparity; layer: int (H, W) index of the visible
    layer in the left view; flat: bool (H, W) where that layer is flat;
    occluded: bool (H, W) left pixels whose surface point is hidden in the
    right view (or falls outside it)."""

    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray
    layer: np.ndarray
    flat: np.ndarray
    occluded: np.ndarray


def _layer_disp(layer: Layer, xx: np.ndarray, yy: np.ndarray) -> np.ndarray:
    return (layer.d0 + layer.dx * xx + layer.dy * yy).astype(np.float32)


def _inside(layer: Layer, xl: np.ndarray, yy: np.ndarray, w: int, h: int) -> np.ndarray:
    x0, y0, x1, y1 = layer.box if layer.box is not None else (-10**6, -10**6, 10**6, 10**6)
    return (xl >= x0) & (xl < x1) & (yy >= y0) & (yy < y1)


def render_scene(layers: list[Layer], h: int, w: int, *, noise_sigma: float = 2.0, seed: int = 0) -> StereoScene:
    """Render both views of ``layers`` (see the module docstring) and add
    independent Gaussian camera noise of ``noise_sigma`` grey levels to each."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    depth_l = np.full((h, w), -np.inf, np.float32)
    depth_r = np.full((h, w), -np.inf, np.float32)
    left = np.zeros((h, w, 3), np.float32)
    right = np.zeros((h, w, 3), np.float32)
    layer_l = np.full((h, w), -1, np.int32)
    layer_r = np.full((h, w), -1, np.int32)
    for i, layer in enumerate(layers):
        tex = layer.texture
        # left view: texel (x, y)
        d_l = _layer_disp(layer, xx, yy)
        m_l = _inside(layer, xx, yy, w, h) & (d_l > depth_l)
        left[m_l] = tex[:h, :w][m_l]
        depth_l[m_l] = d_l[m_l]
        layer_l[m_l] = i
        # right view: x_r = x_l - (d0 + dx x_l + dy y)  ->  x_l = (x_r + d0 + dy y) / (1 - dx)
        xl = (xx + layer.d0 + layer.dy * yy) / (1.0 - layer.dx)
        d_r = _layer_disp(layer, xl, yy)
        m_r = _inside(layer, xl, yy, w, h) & (d_r > depth_r) & (xl >= 0) & (xl <= tex.shape[1] - 1)
        samp = cv2.remap(tex, xl.astype(np.float32), yy, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
        right[m_r] = samp[m_r]
        depth_r[m_r] = d_r[m_r]
        layer_r[m_r] = i
    if np.any(layer_l < 0):
        raise ValueError("layers leave part of the left view empty; add a background layer")
    rng = np.random.default_rng(seed)

    def camera(img):
        noisy = img * 255.0 + rng.normal(0.0, noise_sigma, img.shape)
        return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)

    disparity = depth_l.astype(np.float32)
    xr = np.rint(xx - disparity).astype(np.intp)
    inside = (xr >= 0) & (xr < w)
    seen = np.take_along_axis(layer_r, np.clip(xr, 0, w - 1), axis=1)
    occluded = ~inside | (seen != layer_l)
    flat_ids = np.array([layer.flat for layer in layers], bool)
    return StereoScene(left=camera(left), right=camera(right), disparity=disparity, layer=layer_l,
                       flat=flat_ids[layer_l], occluded=occluded)


def textured_room(h: int, w: int, *, texture: str = "fractal", noise_sigma: float = 2.0, flat_top: float = 0.5,
                  seed: int = 0, d_far: float = 12.0, d_near: float = 30.0) -> StereoScene:
    """An indoor view: a flat ceiling over the top ``flat_top`` of the frame
    (grey + camera noise only), below it a textured back wall (``d_far``), a
    slanted textured floor rising towards the camera, and a textured box in
    front (``d_near``)."""
    m = int(d_near) + 40
    tex = TEXTURES[texture]
    ceiling_rows = int(round(h * flat_top))
    layers = [
        Layer(tex(h, w + m, seed), d0=d_far),  # back wall, fills the frame
        Layer(flat_texture(h, w + m), d0=d_far + 0.2 + 0.05 * ceiling_rows, dy=-0.05, box=(-m, 0, w + m, ceiling_rows),
              flat=True),
    ]
    floor_y0 = ceiling_rows + (h - ceiling_rows) // 2
    if floor_y0 < h - 2:
        # floor: disparity grows from d_far at its far edge to ~d_near at the bottom
        slope = (d_near - d_far) / max(h - floor_y0, 1)
        layers.append(Layer(tex(h, w + m, seed + 11), d0=d_far + 0.01 - slope * floor_y0, dy=slope,
                            box=(-m, floor_y0, w + m, h)))
    bx0, bx1 = int(0.55 * w), int(0.8 * w)
    by0 = max(ceiling_rows - h // 8, 0)
    layers.append(Layer(TEXTURES["wood"](h, w + m, seed + 21), d0=d_near, box=(bx0, by0, bx1, h - h // 10)))
    return render_scene(layers, h, w, noise_sigma=noise_sigma, seed=seed + 99)


def textured_scene(h: int, w: int, *, texture: str, noise_sigma: float = 2.0, seed: int = 0) -> StereoScene:
    """No flat surface: a textured slanted background and two textured
    foreground planes at different depths (occlusions, slant)."""
    m = 80
    tex = TEXTURES[texture]
    layers = [
        Layer(tex(h, w + m, seed), d0=10.0, dx=8.0 / w),
        Layer(tex(h, w + m, seed + 5), d0=22.0, dy=4.0 / h, box=(w // 8, h // 5, w // 2, h)),
        Layer(TEXTURES["foliage" if texture != "foliage" else "wood"](h, w + m, seed + 9), d0=34.0,
              box=(int(0.62 * w), h // 3, int(0.9 * w), int(0.85 * h))),
    ]
    return render_scene(layers, h, w, noise_sigma=noise_sigma, seed=seed + 99)


def flat_with_noise(h: int, w: int, *, noise_sigma: float, grey: float = 0.5, seed: int = 0) -> StereoScene:
    """A frame filled by one flat surface at 8 px: nothing to match but noise."""
    return render_scene([Layer(flat_texture(h, w + 40, grey=grey), d0=8.0, flat=True)], h, w,
                        noise_sigma=noise_sigma, seed=seed)
