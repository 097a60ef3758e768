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
        answer: uniqueness or speckle rejection) and ``lr_consistent`` bool
        ``(H, W)`` (False wherever the disparity is ``NaN``).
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
