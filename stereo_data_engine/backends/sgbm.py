"""Classical teacher: OpenCV semi-global block matching with a left-right
consistency check.

No model weights and no GPU: the baseline teacher for tests, smoke runs and
sources where a learned teacher is unavailable. Its labels are far noisier
than FoundationStereo's; the LR check and the normal-consistency filter are
what make them usable.
"""

from __future__ import annotations

import cv2
import numpy as np

from .base import BackendConfigError, BackendIdentity, FrameRef, TeacherOutput

_MODES = {
    "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,  # 8 paths in 3 passes; fast, little memory
    "sgbm": cv2.STEREO_SGBM_MODE_SGBM,  # 5 paths, single pass
    "hh": cv2.STEREO_SGBM_MODE_HH,  # full 8 paths; memory ~ H * W * D
}


class SGBMTeacher:
    """``cv2.StereoSGBM`` on the left view, again on the mirrored pair for the
    right view, and a left-right check between the two.

    Options (constructor keywords):

    block_size: odd matching window (5). Smaller keeps thin structures, larger
        is steadier on weak texture.
    p1_factor, p2_factor: smoothness penalties ``P1 = p1_factor * 3 *
        block_size**2`` (8) and ``P2 = p2_factor * 3 * block_size**2`` (32),
        OpenCV's recommendation for 3-channel input.
    uniqueness_ratio: % by which the best cost must beat the second best (10).
    speckle_window_size, speckle_range: connected regions smaller than the
        window (100 px) whose disparity varies by at most ``speckle_range`` px
        (2) are removed -- isolated blobs are almost always mismatches.
    pre_filter_cap: clip of the x-derivative prefilter (63, the maximum).
    lr_threshold_px: a pixel is LR-consistent if
        ``|dL(x) - dR(x - dL(x))| <= lr_threshold_px`` (1.0), with the right
        position rounded to the nearest pixel.
    mode: ``"3way"`` (default), ``"sgbm"`` or ``"hh"``.

    Confidence (applied to both views before the LR check, so an unmatched
    pixel is ``NaN`` and never LR-consistent, hence never labelled). SGBM
    answers everywhere, including where nothing can be matched: on a flat
    surface (a ceiling, a wall, an overcast sky) the two views hold only
    their own camera noise, and the path smoothing carries values from the
    bottom of the window into both views alike, so they pass the LR check.
    Two tests remove those answers:

    min_texture, noise_factor: a pixel is matched only where its matching
        window has texture above ``max(min_texture, noise_factor * noise)``
        grey levels (0.3 and 0.8; ``min_texture=0`` turns the test off,
        ``noise_factor=0`` makes it a fixed threshold). Texture is
        :func:`texture_energy` (RMS x-gradient of the smoothed luma over the
        block), ``noise`` the pair's estimated camera noise
        (:func:`camera_noise`), so the threshold follows the footage: pixel
        noise cannot be matched (it differs between the eyes) and a weak
        texture that clean footage matches is noise-level on a noisy camera.
        Measured at 540x960 (flat grey, Gaussian noise of sigma 1, 2, 3, 4
        grey levels per channel): texture reaches at most 0.34, 0.55, 0.94,
        1.20 while the threshold is 0.42, 0.78, 1.16, 1.53, so no pixel
        survives; on 1/f-noise, wood and foliage scenes 96-99 % of the
        LR-consistent coverage stays (83 % for wood at sigma 4); a
        low-contrast painted wall (about 20 grey levels of relief) keeps
        75 % at sigma 1 and 16-35 % at sigma 2-4, where SGBM's answers there
        are mostly right but no window test can tell them from noise; the
        demo keeps 80 % of its pixels against 91 % and its EPE over
        LR-consistent non-sky pixels falls from 1.35 to 0.51 px (the range
        test does most of that).
    range_edge_px: px (1.0; 0 turns the test off). Answers within this of
        either end of the search window (``d < min_disparity +
        range_edge_px`` or ``d > min_disparity + num_disparities - 1 -
        range_edge_px``) are unmatched: the window is the sparse matches'
        range plus a 16 px margin, so a true match there is rare, while an
        unmatched pixel ends at the floor. The one true loss is content
        below 1 px on a window clamped at 0 (parallel footage), which is
        beyond SGBM's resolution anyway.

    Deterministic: the same inputs and options give bit-identical outputs.
    """

    def __init__(
        self,
        *,
        block_size: int = 5,
        p1_factor: int = 8,
        p2_factor: int = 32,
        uniqueness_ratio: int = 10,
        speckle_window_size: int = 100,
        speckle_range: int = 2,
        pre_filter_cap: int = 63,
        lr_threshold_px: float = 1.0,
        mode: str = "3way",
        min_texture: float = 0.3,
        noise_factor: float = 0.8,
        range_edge_px: float = 1.0,
    ):
        problems = []
        if not (isinstance(block_size, int) and 1 <= block_size <= 11 and block_size % 2 == 1):
            problems.append(f"block_size must be an odd int in [1, 11], got {block_size!r}")
        if not (isinstance(p1_factor, int) and isinstance(p2_factor, int) and 0 < p1_factor < p2_factor):
            problems.append(f"need integers 0 < p1_factor < p2_factor, got {p1_factor!r}, {p2_factor!r}")
        if not (isinstance(uniqueness_ratio, int) and 0 <= uniqueness_ratio <= 100):
            problems.append(f"uniqueness_ratio must be an int in [0, 100], got {uniqueness_ratio!r}")
        if not (isinstance(speckle_window_size, int) and speckle_window_size >= 0):
            problems.append(f"speckle_window_size must be an int >= 0, got {speckle_window_size!r}")
        if not (isinstance(speckle_range, int) and speckle_range >= 0):
            problems.append(f"speckle_range must be an int >= 0, got {speckle_range!r}")
        if not (isinstance(pre_filter_cap, int) and 1 <= pre_filter_cap <= 63):
            problems.append(f"pre_filter_cap must be an int in [1, 63], got {pre_filter_cap!r}")
        if not (isinstance(lr_threshold_px, (int, float)) and lr_threshold_px > 0):
            problems.append(f"lr_threshold_px must be > 0, got {lr_threshold_px!r}")
        for name, value in (("min_texture", min_texture), ("noise_factor", noise_factor),
                            ("range_edge_px", range_edge_px)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (0 <= value < 256):
                problems.append(f"{name} must be a number in [0, 256), got {value!r}")
        if mode not in _MODES:
            problems.append(f"mode must be one of {', '.join(_MODES)}, got {mode!r}")
        if problems:
            raise BackendConfigError("sgbm: " + "; ".join(problems))

        self.block_size = block_size
        self.p1 = p1_factor * 3 * block_size**2
        self.p2 = p2_factor * 3 * block_size**2
        self.uniqueness_ratio = uniqueness_ratio
        self.speckle_window_size = speckle_window_size
        self.speckle_range = speckle_range
        self.pre_filter_cap = pre_filter_cap
        self.lr_threshold_px = float(lr_threshold_px)
        self.mode = mode
        self.min_texture = float(min_texture)
        self.noise_factor = float(noise_factor)
        self.range_edge_px = float(range_edge_px)
        self.identity = BackendIdentity(
            kind="sgbm",
            spec="sgbm",
            params={
                "mode": mode,
                "block_size": block_size,
                "P1": self.p1,
                "P2": self.p2,
                "uniqueness_ratio": uniqueness_ratio,
                "speckle_window_size": speckle_window_size,
                "speckle_range": speckle_range,
                "pre_filter_cap": pre_filter_cap,
                "lr_threshold_px": self.lr_threshold_px,
                "min_texture": self.min_texture,
                "noise_factor": self.noise_factor,
                "range_edge_px": self.range_edge_px,
                "opencv": cv2.__version__,  # results can change between OpenCV releases
            },
        )
        # One matcher, re-ranged per call (its internal buffers are reused
        # across frames). Not thread-safe: one teacher per worker thread.
        self._sgbm = cv2.StereoSGBM_create(
            minDisparity=0,
            numDisparities=16,
            blockSize=self.block_size,
            P1=self.p1,
            P2=self.p2,
            disp12MaxDiff=-1,  # OpenCV's internal LR check is off; ours is below
            preFilterCap=self.pre_filter_cap,
            uniquenessRatio=self.uniqueness_ratio,
            speckleWindowSize=self.speckle_window_size,
            speckleRange=self.speckle_range,
            mode=_MODES[self.mode],
        )

    def __call__(
        self, left: np.ndarray, right: np.ndarray, *, min_disparity: int, num_disparities: int, ref: FrameRef
    ) -> TeacherOutput:
        """left, right: uint8 ``(H, W, 3)`` RGB, rectified, same shape.
        Searches ``[min_disparity, min_disparity + num_disparities)``;
        ``num_disparities`` must be a positive multiple of 16.

        Returns disparity float32 ``(H, W)`` (``NaN`` where SGBM has no
        answer -- uniqueness or speckle rejection -- or where the confidence
        tests find nothing matched) and ``lr_consistent`` bool ``(H, W)``
        (False wherever the disparity is ``NaN``).
        """
        for name, img in (("left", left), ("right", right)):
            if not isinstance(img, np.ndarray) or img.dtype != np.uint8:
                raise ValueError(f"sgbm: {name} must be a uint8 array, got {getattr(img, 'dtype', type(img))}")
            if img.ndim != 3 or img.shape[2] != 3:
                raise ValueError(f"sgbm: {name} must be (H, W, 3) RGB, got shape {img.shape}")
        if left.shape != right.shape:
            raise ValueError(f"sgbm: left {left.shape} and right {right.shape} differ in shape")
        if isinstance(min_disparity, bool) or not isinstance(min_disparity, (int, np.integer)):
            raise ValueError(f"sgbm: min_disparity must be an int, got {min_disparity!r}")
        if (
            isinstance(num_disparities, bool)
            or not isinstance(num_disparities, (int, np.integer))
            or num_disparities <= 0
            or num_disparities % 16
        ):
            raise ValueError(f"sgbm: num_disparities must be a positive multiple of 16, got {num_disparities!r}")
        w = left.shape[1]
        min_d, num_d = int(min_disparity), int(num_disparities)
        if max(abs(min_d), abs(min_d + num_d)) >= w:
            raise ValueError(f"sgbm: search range [{min_d}, {min_d + num_d}) does not fit a {w} px wide image")

        disp_l = self._disparity(left, right, min_d, num_d)
        # The right view's disparity: mirroring both views and swapping them
        # turns "match right pixels in the left view" into the usual left-view
        # problem with the same (positive) disparities: a point at x_r, x_l
        # lands at W-1-x_r in the new left and W-1-x_l in the new right.
        disp_r = self._disparity(right[:, ::-1], left[:, ::-1], min_d, num_d)[:, ::-1]
        # Unmatched pixels go before the LR check, in both views: a right
        # pixel on a flat surface must not vouch for a left one.
        threshold = self.texture_threshold(left, right)
        self._drop_unconfident(disp_l, left, min_d, num_d, threshold)
        self._drop_unconfident(disp_r, right, min_d, num_d, threshold)
        return TeacherOutput(disparity=disp_l, lr_consistent=self._lr_check(disp_l, disp_r))

    def _disparity(self, left: np.ndarray, right: np.ndarray, min_d: int, num_d: int) -> np.ndarray:
        """float32 (H, W) left-view disparity, NaN where invalid."""
        h, w = left.shape[:2]
        # StereoSGBM leaves columns x < min_d + num_d (and x >= W + min_d when
        # min_d < 0) invalid because part of the range falls off the image.
        # Zero padding gives those pixels a full range: pixels whose match
        # truly is outside the right view get garbage, which the LR check
        # flags, and all the others get an answer.
        pad_l = max(min_d + num_d, 0)
        pad_r = max(-min_d, 0)
        left, right = np.ascontiguousarray(left), np.ascontiguousarray(right)  # flipped views
        if pad_l or pad_r:
            left = cv2.copyMakeBorder(left, 0, 0, pad_l, pad_r, cv2.BORDER_CONSTANT, value=0)
            right = cv2.copyMakeBorder(right, 0, 0, pad_l, pad_r, cv2.BORDER_CONSTANT, value=0)
        self._sgbm.setMinDisparity(min_d)
        self._sgbm.setNumDisparities(num_d)
        raw = self._sgbm.compute(left, right)[:, pad_l : pad_l + w]
        # Fixed point with 4 fractional bits; invalid is (min_d - 1) * 16.
        disp = raw.astype(np.float32) / np.float32(16.0)
        disp[raw < min_d * 16] = np.nan
        return np.ascontiguousarray(disp)

    def texture_threshold(self, left: np.ndarray, right: np.ndarray) -> float:
        """Grey levels: ``max(min_texture, noise_factor * noise)`` with
        ``noise`` the larger :func:`camera_noise` of the two views (uint8
        (H, W, 3) RGB); 0 when ``min_texture`` is 0 (test off)."""
        if self.min_texture <= 0:
            return 0.0
        noise = max(camera_noise(left), camera_noise(right)) if self.noise_factor > 0 else 0.0
        return max(self.min_texture, self.noise_factor * noise)

    def _drop_unconfident(self, disp: np.ndarray, image: np.ndarray, min_d: int, num_d: int, threshold: float) -> None:
        """Set ``disp`` (float32 (H, W), that view's disparity) to NaN in
        place where ``image`` (uint8 (H, W, 3) RGB, the same view) has too
        little texture in the matching window or the answer sits at an end
        of the search window. See the class docstring."""
        if self.range_edge_px > 0:
            with np.errstate(invalid="ignore"):
                at_edge = (disp < min_d + self.range_edge_px) | (disp > min_d + num_d - 1 - self.range_edge_px)
            disp[at_edge] = np.nan
        if threshold > 0:
            disp[texture_energy(image, self.block_size) < threshold] = np.nan

    def _lr_check(self, disp_l: np.ndarray, disp_r: np.ndarray) -> np.ndarray:
        """bool (H, W): ``|dL(x) - dR(round(x - dL(x)))| <= threshold``."""
        h, w = disp_l.shape
        x = np.arange(w, dtype=np.float32)[None, :]
        valid = np.isfinite(disp_l)
        xr = np.rint(x - np.where(valid, disp_l, 0.0))
        valid &= (xr >= 0) & (xr <= w - 1)
        xr_idx = np.clip(xr, 0, w - 1).astype(np.intp)
        d_r = np.take_along_axis(disp_r, xr_idx, axis=1)
        with np.errstate(invalid="ignore"):  # NaN on either side -> inconsistent
            ok = np.abs(disp_l - d_r) <= self.lr_threshold_px
        return valid & ok


def texture_energy(image: np.ndarray, block_size: int) -> np.ndarray:
    """The texture a matching window sees, in grey levels per px.

    ``sqrt(box_b((d/dx (G_1 * Y))**2))``: ``Y`` the BT.601 luma of ``image``
    (uint8 (H, W, 3) RGB), ``G_1`` a Gaussian of sigma 1 px, ``d/dx`` the
    central difference ``(Y[x+1] - Y[x-1]) / 2``, ``box_b`` the mean over a
    ``block_size`` square (borders reflected). Only x-texture counts: the
    matcher searches along rows. Returns float32 (H, W).
    """
    grey = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY).astype(np.float32)
    grey = cv2.GaussianBlur(grey, (0, 0), 1.0, borderType=cv2.BORDER_REFLECT)
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=1, scale=0.5, borderType=cv2.BORDER_REFLECT)
    energy = cv2.boxFilter(gx * gx, -1, (block_size, block_size), borderType=cv2.BORDER_REFLECT)
    return np.sqrt(np.maximum(energy, 0.0, out=energy), out=energy)


# Immerkaer's noise operator: zero on any locally quadratic image, so mostly
# noise; white noise of sigma s gives E|Y * N| = 6 s sqrt(2 / pi).
_NOISE_KERNEL = np.float32([[1, -2, 1], [-2, 4, -2], [1, -2, 1]])
_NOISE_FLOOR = 0.25  # grey levels: below this a window is clipped, synthetic or wiped by compression
_NOISE_PERCENTILE = 5.0


def camera_noise(image: np.ndarray) -> float:
    """Estimated camera-noise sigma of ``image`` (uint8 (H, W, 3) RGB), in
    grey levels of its BT.601 luma.

    Immerkaer's estimator ``sqrt(pi/2) / 6 * mean|Y * N|`` per 7x7 window,
    then a low percentile (5th) over the windows: texture only adds to the
    operator's response, so the least textured windows measure the noise.
    Windows that reach a dead pixel (a 3x3 neighbourhood of one value:
    clipped highlights, letterbox bars, synthetic flat colour) or read below
    0.25 grey levels (areas a codec wiped flat) carry no noise to measure
    and are skipped, so a black border cannot talk the threshold down. 0.0 when fewer than 1 %
    of the windows remain.
    """
    luma = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    response = np.abs(cv2.filter2D(luma.astype(np.float32), -1, _NOISE_KERNEL, borderType=cv2.BORDER_REFLECT))
    local = cv2.boxFilter(response, -1, (7, 7), borderType=cv2.BORDER_REFLECT)
    # Dead pixels (a 3x3 neighbourhood of one value: clipped, synthetic or a
    # bar) carry no noise, and the operator ignores straight edges, so a
    # window that reaches one would read low: skip them.
    square = np.ones((3, 3), np.uint8)
    dead = (cv2.dilate(luma, square) == cv2.erode(luma, square)).view(np.uint8)
    near_dead = cv2.dilate(dead, np.ones((9, 9), np.uint8)) > 0
    # Every other window in each direction: they overlap, so the percentile
    # barely moves, and it costs a quarter.
    local = local[::2, ::2] * np.float32(np.sqrt(np.pi / 2) / 6)
    kept = local[(local >= _NOISE_FLOOR) & ~near_dead[::2, ::2]]
    if kept.size < 0.01 * local.size:
        return 0.0
    return float(np.percentile(kept, _NOISE_PERCENTILE))
