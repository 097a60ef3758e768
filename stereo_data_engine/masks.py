"""Per-frame masks and the keep/reject decision: pure functions on arrays.

One frame goes through, in order:

1. :func:`detect_sky_heuristic` (or a sky model) -> ``sky``;
2. :func:`compute_masks` -> :class:`FrameMasks` (teacher-valid,
   left-right consistent, sky, normal-consistent, mono-known);
3. :func:`frame_fractions` -> :class:`FrameFractions`;
4. :func:`decide_keep` with :class:`KeepThresholds` -> ``None`` (keep) or one
   reason string whose token before the colon is stable (stats group by
   :func:`reason_token`);
5. kept frames: :func:`label_disparity` (the label written to ``disp.png``)
   and :func:`encode_mask_flags` (``mask.png``).

All masks are ``bool (H, W)``; disparity follows
:mod:`stereo_data_engine.conventions` (float32, ``NaN`` unknown).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .conventions import MaskFlag

__all__ = [
    "detect_sky_heuristic",
    "FrameMasks",
    "compute_masks",
    "FrameFractions",
    "frame_fractions",
    "encode_mask_flags",
    "decode_mask_flags",
    "KeepThresholds",
    "decide_keep",
    "reason_token",
    "label_disparity",
    "REASON_ALL_SKY",
    "REASON_TOO_MUCH_SKY",
    "REASON_LOW_VALID",
    "REASON_LOW_CONSISTENCY",
]

# Stable reason tokens (the part of a reason string before the colon).
REASON_ALL_SKY = "all_sky"
REASON_TOO_MUCH_SKY = "too_much_sky"
REASON_LOW_VALID = "low_valid_fraction"
REASON_LOW_CONSISTENCY = "low_consistency"

_ALL_FLAGS = int(MaskFlag.TEACHER_VALID | MaskFlag.NORMAL_CONSISTENT | MaskFlag.SKY | MaskFlag.LR_CONSISTENT)


# ---------------------------------------------------------------- input checks


def _check_mask(name: str, mask: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    if not isinstance(mask, np.ndarray):
        raise TypeError(f"{name} must be a numpy array, got {type(mask).__name__}")
    if mask.dtype != bool:
        raise TypeError(f"{name} must be a bool (H, W) mask, got dtype {mask.dtype}")
    if mask.shape != shape:
        raise ValueError(f"{name} must have shape {shape} (the disparity's), got {mask.shape}")
    return mask


def _check_float_map(name: str, arr: np.ndarray) -> np.ndarray:
    if not isinstance(arr, np.ndarray):
        raise TypeError(f"{name} must be a numpy array, got {type(arr).__name__}")
    if arr.ndim != 2:
        raise ValueError(f"{name} must be (H, W), got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.floating):
        raise TypeError(f"{name} must be a float (H, W) array, got dtype {arr.dtype}")
    return arr


# ---------------------------------------------------------------- sky


def detect_sky_heuristic(
    image_rgb: np.ndarray,
    disparity: np.ndarray,
    *,
    texture_threshold: float = 3.0,
    max_sky_disparity: float = 1.0,
    min_area_fraction: float = 0.01,
    cell_px: int = 4,
    max_working_width: int = 1024,
) -> np.ndarray:
    """Classical sky detector: smooth, far regions connected to the top border.

    A pixel is sky when all of these hold:

    - *low texture*: the mean L1 Sobel gradient ``|g_x| + |g_y|`` of the grey
      image (central-difference scale, grey levels 0-255 per pixel) over its
      ``cell_px`` cell and the 8 neighbouring cells (about 12x12 px) is below
      ``texture_threshold``;
    - *far or unmatched*: the teacher has no disparity there (``NaN``) or a
      disparity below ``max_sky_disparity`` px, both at the pixel itself and
      for at least half of its cell;
    - *connected to the top*: its cell belongs to an 8-connected component of
      such cells that touches the top image row and covers at least
      ``min_area_fraction`` of the image.

    The gradient is measured at full resolution (fine texture must not be
    averaged away before it is measured), then averaged per cell; the
    component analysis runs on the cell grid and the result is upsampled
    (nearest) and intersected with the per-pixel disparity rule. Near a
    skyline the texture average is high, so the mask stops a few pixels short
    of it: the error is on the side of keeping the teacher's label.

    Defaults, checked on a synthetic scene with a smooth vertical sky gradient
    (~0.5 level/px) over random texture (see ``tests/test_masks.py``):
    ``texture_threshold=3.0`` accepts sensor noise up to sigma ~4 levels
    (mean L1 Sobel gradient ~0.7 sigma) while foliage, ground and buildings
    are well above; ``max_sky_disparity=1.0`` px, so a far pixel wrongly called
    sky (labelled 0) is off by less than one pixel; if the pipeline shifted
    the pair by ``s`` px to remove negative disparities, pass ``s + 1``;
    ``min_area_fraction=0.01`` drops small smooth patches touching the top.

    Limitations: a teacher that smears foreground disparity into the sky
    hides that sky; smooth, far, top-touching non-sky (haze, distant snow)
    is called sky, at a label error below ``max_sky_disparity``.

    Args:
        image_rgb: ``uint8 (H, W, 3)`` RGB left image.
        disparity: ``float (H, W)`` teacher disparity, ``NaN`` unknown.
        texture_threshold: grey levels per pixel (of the working image).
        max_sky_disparity: px, in the disparity's own units.
        min_area_fraction: in ``[0, 1]``, of the whole image.
        cell_px: cell size of the texture average and the component analysis.
        max_working_width: wider images are first resized (area) to this
            width, which bounds the cost on 4K frames.

    Returns:
        ``bool (H, W)``, True for sky.
    """
    if not isinstance(image_rgb, np.ndarray) or image_rgb.dtype != np.uint8 or image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
        raise ValueError(
            f"image_rgb must be uint8 (H, W, 3), got "
            f"{getattr(image_rgb, 'dtype', type(image_rgb).__name__)} {getattr(image_rgb, 'shape', '')}"
        )
    disparity = _check_float_map("disparity", disparity)
    h, w = image_rgb.shape[:2]
    if disparity.shape != (h, w):
        raise ValueError(f"disparity must have the image's shape {(h, w)}, got {disparity.shape}")
    if not texture_threshold > 0:
        raise ValueError(f"texture_threshold must be > 0, got {texture_threshold}")
    if not np.isfinite(max_sky_disparity):
        raise ValueError(f"max_sky_disparity must be finite, got {max_sky_disparity}")
    if not 0.0 <= min_area_fraction <= 1.0:
        raise ValueError(f"min_area_fraction must be in [0, 1], got {min_area_fraction}")
    if cell_px < 1 or max_working_width < 16:
        raise ValueError(f"cell_px must be >= 1 and max_working_width >= 16, got {cell_px}, {max_working_width}")
    if h < 3 or w < 3:
        raise ValueError(f"image must be at least 3x3, got {(h, w)}")

    gray = cv2.cvtColor(np.ascontiguousarray(image_rgb), cv2.COLOR_RGB2GRAY)
    if w > max_working_width:
        work_h = max(3, round(h * max_working_width / w))
        gray = cv2.resize(gray, (max_working_width, work_h), interpolation=cv2.INTER_AREA)
    work_h, work_w = gray.shape
    # L1 gradient |gx| + |gy| (central-difference scale, grey levels per
    # pixel), stored as uint8 in quarter levels: int16 Sobel and saturating
    # uint8 arithmetic are ~4x faster than float magnitudes, and values
    # saturate only above 63 levels/px, far beyond any threshold.
    gx = cv2.Sobel(gray, cv2.CV_16S, 1, 0, ksize=3, borderType=cv2.BORDER_REPLICATE)
    gy = cv2.Sobel(gray, cv2.CV_16S, 0, 1, ksize=3, borderType=cv2.BORDER_REPLICATE)
    quarter_levels = cv2.add(cv2.convertScaleAbs(gx, alpha=0.5), cv2.convertScaleAbs(gy, alpha=0.5))

    grid = (max(1, -(-work_w // cell_px)), max(1, -(-work_h // cell_px)))  # (cols, rows) for cv2
    texture = cv2.resize(quarter_levels, grid, interpolation=cv2.INTER_AREA).astype(np.float32)
    texture = cv2.blur(texture, (3, 3), borderType=cv2.BORDER_REPLICATE)
    texture *= np.float32(0.25)

    # ~(d >= max) is True for NaN and for small disparities alike.
    far = ~(disparity >= np.float32(max_sky_disparity))
    far_share = cv2.resize(far.view(np.uint8).astype(np.float32), grid, interpolation=cv2.INTER_AREA)

    candidate = ((texture < texture_threshold) & (far_share >= 0.5)).astype(np.uint8)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(candidate, connectivity=8)
    touching = np.unique(labels[0])
    touching = touching[touching != 0]  # label 0 is the background
    min_cells = min_area_fraction * grid[0] * grid[1]
    keep = np.zeros(count, dtype=bool)
    keep[touching[stats[touching, cv2.CC_STAT_AREA] >= min_cells]] = True
    sky_cells = keep[labels].view(np.uint8)
    sky = cv2.resize(sky_cells, (w, h), interpolation=cv2.INTER_NEAREST).view(bool)
    return sky & far


# ---------------------------------------------------------------- masks


@dataclass(frozen=True, eq=False)  # arrays: compare fields explicitly
class FrameMasks:
    """The masks of one frame, all ``bool (H, W)``.

    Attributes:
        teacher_valid: the teacher has a disparity (finite and > 0).
        lr_consistent: passed the teacher's left-right check (a subset of
            ``teacher_valid``). Without a check it equals ``teacher_valid``
            and ``lr_checked`` is False.
        sky: sky (from the sky detector).
        normal_consistent: teacher and mono normals agree within the threshold,
            teacher-valid, not sky. All False when the check was skipped.
        mono_known: the monocular normal is known. All False when skipped.
        normal_check_skipped: True when there was no monocular model.
        lr_checked: True when the teacher ran a left-right check. Flag 8
            (``MaskFlag.LR_CONSISTENT``) is written only then; a frame whose
            teacher ran no check has no flag 8 anywhere, which readers must
            take as "not checked" (the metadata names the teacher), not
            "failed".
    """

    teacher_valid: np.ndarray
    lr_consistent: np.ndarray
    sky: np.ndarray
    normal_consistent: np.ndarray
    mono_known: np.ndarray
    normal_check_skipped: bool
    lr_checked: bool = False

    @property
    def shape(self) -> tuple[int, int]:
        return self.teacher_valid.shape


def compute_masks(
    disparity: np.ndarray,
    lr_consistent: np.ndarray | None,
    sky: np.ndarray | None,
    normal_angle_deg: np.ndarray | None,
    *,
    threshold_deg: float,
    mono_known: np.ndarray | None = None,
) -> FrameMasks:
    """Build the masks of a frame.

    Typical use::

        n_teacher = normals_from_disparity(teacher.disparity, K, sigma)
        n_mono = normals_from_depth(mono_depth, K, sigma)
        masks = compute_masks(teacher.disparity, teacher.lr_consistent, sky,
                              normal_angle_deg(n_teacher, n_mono),
                              threshold_deg=30.0,
                              mono_known=np.isfinite(n_mono[..., 0]))

    Args:
        disparity: ``float (H, W)`` teacher disparity, ``NaN`` unknown.
        lr_consistent: ``bool (H, W)`` from the teacher's left-right check, or
            ``None`` when the teacher has none (then the mask equals
            ``teacher_valid`` and ``lr_checked`` is False).
        sky: ``bool (H, W)``, or ``None`` for "no sky detector" (no sky).
        normal_angle_deg: ``float (H, W)`` angle between teacher and mono
            normals (``NaN`` where either is unknown), or ``None`` when there
            is no monocular model: the check is skipped.
        threshold_deg: in ``(0, 180)``; consistent means ``angle < threshold``.
        mono_known: ``bool (H, W)`` where the mono normal is known, e.g.
            ``np.isfinite(mono_normals[..., 0])``; pass it whenever you have
            it. A ``NaN`` angle alone cannot tell a teacher hole (counts
            against the frame) from a mono hole (does not), so without it the
            mask is inferred: the teacher normal is known exactly where the
            3x3 neighbourhood of a pixel is teacher-valid and inside the image
            (the rule of :mod:`stereo_data_engine.normals`), and a ``NaN``
            angle there means a mono hole; where the teacher normal is unknown
            the mono normal is assumed known. The inference equals the exact
            mask except at pixels where both normals are unknown (including
            the 1-pixel image border), which it counts against the frame.

    Returns:
        :class:`FrameMasks`.
    """
    disparity = _check_float_map("disparity", disparity)
    shape = disparity.shape
    if not 0.0 < threshold_deg < 180.0:
        raise ValueError(f"threshold_deg must be in (0, 180), got {threshold_deg}")
    teacher_valid = np.isfinite(disparity) & (disparity > 0)

    if lr_consistent is None:
        lr, lr_checked = teacher_valid.copy(), False
    else:
        lr, lr_checked = _check_mask("lr_consistent", lr_consistent, shape) & teacher_valid, True

    sky = np.zeros(shape, bool) if sky is None else _check_mask("sky", sky, shape).copy()

    if normal_angle_deg is None:
        if mono_known is not None:
            raise ValueError("mono_known given without normal_angle_deg; pass both or neither")
        skipped = True
        consistent = np.zeros(shape, bool)
        known = np.zeros(shape, bool)
    else:
        angle = _check_float_map("normal_angle_deg", normal_angle_deg)
        if angle.shape != shape:
            raise ValueError(f"normal_angle_deg must have shape {shape}, got {angle.shape}")
        if mono_known is None:
            known = ~(_teacher_normal_known(teacher_valid) & np.isnan(angle))
        else:
            known = _check_mask("mono_known", mono_known, shape).copy()
        skipped = False
        consistent = (angle < threshold_deg) & ~sky & teacher_valid  # NaN < x is False
    return FrameMasks(
        teacher_valid=teacher_valid,
        lr_consistent=lr,
        sky=sky,
        normal_consistent=consistent,
        mono_known=known,
        normal_check_skipped=skipped,
        lr_checked=lr_checked,
    )


def _teacher_normal_known(teacher_valid: np.ndarray) -> np.ndarray:
    """Where :func:`stereo_data_engine.normals.normals_from_disparity` yields a
    normal: the whole 3x3 neighbourhood is valid and inside the image."""
    eroded = cv2.erode(teacher_valid.view(np.uint8), np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return eroded.view(bool)


# ---------------------------------------------------------------- fractions


@dataclass(frozen=True)
class FrameFractions:
    """Per-frame fractions in ``[0, 1]`` (per pixel, not per image).

    Attributes:
        valid_fraction: ``|teacher_valid & ~sky| / |~sky|``; 0.0 if no
            non-sky pixel.
        sky_fraction: ``|sky| / (H * W)``.
        consistent_fraction: ``|normal_consistent & ~sky & mono_known| /
            |~sky & mono_known|``: pixels where the teacher has no label count
            as not consistent, pixels where the mono model has none are left
            out. 0.0 if the denominator is empty; ``None`` when the normal
            check was skipped.
        lr_consistent_fraction: ``|lr_consistent & ~sky| / |~sky|``; 0.0 if no
            non-sky pixel; ``None`` when the teacher ran no left-right check.
        num_pixels: ``H * W``.
        num_non_sky: ``|~sky|``.
        num_checked: ``|~sky & mono_known|`` (0 when skipped).
    """

    valid_fraction: float
    sky_fraction: float
    consistent_fraction: float | None
    lr_consistent_fraction: float | None
    num_pixels: int
    num_non_sky: int
    num_checked: int


def _ratio(num: int, den: int) -> float:
    return num / den if den > 0 else 0.0


def frame_fractions(masks: FrameMasks) -> FrameFractions:
    """Fractions of a frame's masks; see :class:`FrameFractions` for the
    definitions. Empty denominators give 0.0 (never a division by zero)."""
    if not isinstance(masks, FrameMasks):
        raise TypeError(f"masks must be FrameMasks, got {type(masks).__name__}")
    non_sky = ~masks.sky
    num_pixels = int(non_sky.size)
    num_non_sky = int(np.count_nonzero(non_sky))
    valid = _ratio(int(np.count_nonzero(masks.teacher_valid & non_sky)), num_non_sky)
    lr = _ratio(int(np.count_nonzero(masks.lr_consistent & non_sky)), num_non_sky) if masks.lr_checked else None
    if masks.normal_check_skipped:
        consistent, num_checked = None, 0
    else:
        checked = non_sky & masks.mono_known
        num_checked = int(np.count_nonzero(checked))
        consistent = _ratio(int(np.count_nonzero(masks.normal_consistent & checked)), num_checked)
    return FrameFractions(
        valid_fraction=valid,
        sky_fraction=_ratio(num_pixels - num_non_sky, num_pixels),
        consistent_fraction=consistent,
        lr_consistent_fraction=lr,
        num_pixels=num_pixels,
        num_non_sky=num_non_sky,
        num_checked=num_checked,
    )


# ---------------------------------------------------------------- keep decision


@dataclass(frozen=True)
class KeepThresholds:
    """Thresholds of :func:`decide_keep` (fractions in ``[0, 1]``).

    Attributes:
        min_consistent: keep only if ``consistent_fraction >= 0.6`` (the
            paper keeps pairs with more than 60% of non-sky pixels consistent).
        min_valid: reject if under 30% of the non-sky pixels have a teacher
            disparity. With the normal check on this rarely binds; it is the
            main gate when the check is skipped, and 0.3 leaves room for a
            sparse classical teacher (SGBM with LR check) on hard frames.
        max_sky: reject if more than 90% of the frame is sky: little besides
            zero disparity would be supervised.

    The defaults match :class:`stereo_data_engine.config.CurateConfig`.
    """

    min_consistent: float = 0.6
    min_valid: float = 0.3
    max_sky: float = 0.9

    def __post_init__(self) -> None:
        for name in ("min_consistent", "min_valid", "max_sky"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {value}")


def decide_keep(fractions: FrameFractions, thresholds: KeepThresholds = KeepThresholds()) -> str | None:
    """``None`` to keep the frame, else one reason string.

    Rules in order (the first failing one is reported), each reason starting
    with a stable token (see :func:`reason_token`):

    - ``all_sky``: no non-sky pixel;
    - ``too_much_sky``: ``sky_fraction > max_sky``;
    - ``low_valid_fraction``: ``valid_fraction < min_valid``;
    - ``low_consistency``: ``consistent_fraction < min_consistent`` (not
      applied when the normal check was skipped).

    Example:
        >>> f = FrameFractions(0.9, 0.1, 0.42, None, 100, 90, 90)
        >>> decide_keep(f)
        'low_consistency: 0.420 < 0.600'
    """
    if not isinstance(fractions, FrameFractions):
        raise TypeError(f"fractions must be FrameFractions, got {type(fractions).__name__}")
    if fractions.num_non_sky == 0:
        return f"{REASON_ALL_SKY}: all {fractions.num_pixels} pixels are sky"
    if fractions.sky_fraction > thresholds.max_sky:
        return f"{REASON_TOO_MUCH_SKY}: {fractions.sky_fraction:.3f} > {thresholds.max_sky:.3f}"
    if fractions.valid_fraction < thresholds.min_valid:
        return f"{REASON_LOW_VALID}: {fractions.valid_fraction:.3f} < {thresholds.min_valid:.3f}"
    if fractions.consistent_fraction is not None and fractions.consistent_fraction < thresholds.min_consistent:
        reason = f"{REASON_LOW_CONSISTENCY}: {fractions.consistent_fraction:.3f} < {thresholds.min_consistent:.3f}"
        if fractions.num_checked == 0:
            reason += " (no non-sky pixel with a known mono normal)"
        return reason
    return None


def reason_token(reason: str) -> str:
    """The stable, machine-readable part of a reason: text before the first colon.

    >>> reason_token("too_much_sky: 0.950 > 0.900")
    'too_much_sky'
    """
    return reason.split(":", 1)[0].strip()


# ---------------------------------------------------------------- flags and label


def encode_mask_flags(masks: FrameMasks, lr_checked: bool | None = None) -> np.ndarray:
    """``mask.png`` content: ``uint8 (H, W)`` OR of :class:`MaskFlag` bits.

    Bits: 1 teacher-valid, 2 normal-consistent, 4 sky, 8 left-right
    consistent. The bits are the raw masks: a sky pixel may carry bit 1 (the
    teacher produced a value there), but its label in ``disp.png`` is 0
    (see :func:`label_disparity`); bit 4 takes precedence.

    Args:
        masks: :class:`FrameMasks`.
        lr_checked: whether to write bit 8; defaults to ``masks.lr_checked``.
            True when no check ran is an error (the bit would claim one).

    Returns:
        ``uint8 (H, W)``.
    """
    if not isinstance(masks, FrameMasks):
        raise TypeError(f"masks must be FrameMasks, got {type(masks).__name__}")
    if lr_checked is None:
        lr_checked = masks.lr_checked
    elif lr_checked and not masks.lr_checked:
        raise ValueError("lr_checked=True but the teacher ran no left-right check (masks.lr_checked is False)")
    code = masks.teacher_valid.astype(np.uint8)  # bit 1
    code |= masks.normal_consistent.view(np.uint8) << np.uint8(1)
    code |= masks.sky.view(np.uint8) << np.uint8(2)
    if lr_checked:
        code |= masks.lr_consistent.view(np.uint8) << np.uint8(3)
    return code


def decode_mask_flags(code: np.ndarray) -> dict[str, np.ndarray]:
    """Inverse of :func:`encode_mask_flags`.

    Args:
        code: ``uint8 (H, W)`` from ``mask.png``.

    Returns:
        ``{"teacher_valid", "normal_consistent", "sky", "lr_consistent"}`` ->
        ``bool (H, W)``.

    Raises:
        ValueError: wrong dtype/shape or bits other than the four flags (e.g.
            a 0/255 mask written by another tool).
    """
    if not isinstance(code, np.ndarray) or code.dtype != np.uint8 or code.ndim != 2:
        raise ValueError(
            f"mask flags must be uint8 (H, W), got {getattr(code, 'dtype', type(code).__name__)} "
            f"{getattr(code, 'shape', '')}"
        )
    unknown = code & np.uint8(~_ALL_FLAGS & 0xFF)
    if unknown.any():
        raise ValueError(f"mask flags contain unknown bits {int(np.bitwise_or.reduce(unknown, axis=None)):#04x}")
    return {
        "teacher_valid": (code & MaskFlag.TEACHER_VALID) != 0,
        "normal_consistent": (code & MaskFlag.NORMAL_CONSISTENT) != 0,
        "sky": (code & MaskFlag.SKY) != 0,
        "lr_consistent": (code & MaskFlag.LR_CONSISTENT) != 0,
    }


def label_disparity(disparity: np.ndarray, masks: FrameMasks) -> np.ndarray:
    """The disparity label of a kept frame.

    The teacher's disparity where it is valid, 0 at sky (the paper supervises
    sky as zero disparity; sky overrides the teacher), ``NaN`` elsewhere.
    Encoded to ``disp.png`` both 0 and ``NaN`` become code 0; the sky bit
    of ``mask.png`` tells them apart.

    Args:
        disparity: ``float (H, W)`` teacher disparity.
        masks: the frame's :class:`FrameMasks`.

    Returns:
        ``float32 (H, W)``.
    """
    disparity = _check_float_map("disparity", disparity)
    if not isinstance(masks, FrameMasks):
        raise TypeError(f"masks must be FrameMasks, got {type(masks).__name__}")
    if disparity.shape != masks.shape:
        raise ValueError(f"disparity shape {disparity.shape} does not match the masks' {masks.shape}")
    label = np.where(masks.teacher_valid, disparity, np.nan).astype(np.float32, copy=False)
    label[masks.sky] = 0.0
    return label
