"""Depth, disparity and surface normals: pure NumPy/OpenCV functions.

The pseudo-labelling step fits local planes to the teacher disparity and to
the aligned monocular inverse depth over the same pixels and compares their
normals (and the planes themselves) per cell: :func:`compare_local_planes`,
the check the pipeline runs. The per-pixel Sobel normals
(:func:`normals_from_disparity`, :func:`normals_from_depth`,
:func:`normal_angle_deg`) are the building blocks and the reference; on
SGBM's quantised, correlated noise they are too noisy to judge labels by. Everything here follows
:mod:`stereo_data_engine.conventions`: depth and disparity ``float32 (H, W)``
with ``NaN`` for unknown, normals ``float32 (H, W, 3)`` unit vectors in the
camera frame (x right, y down, z forward), ``K`` a ``(3, 3)`` pinhole matrix
in pixels with integer pixel centres (pixel ``(u, v)`` = column ``u``, row
``v``).

How the normals are computed
----------------------------
The paper unprojects the depth to points ``P(u, v) = z(u, v) * r(u, v)``
(``r = K^-1 (u, v, 1)``), takes Sobel derivatives ``P_u, P_v`` and their cross
product. We compute the same cross product with the product rule expanded
analytically: the ray ``r`` is affine in ``(u, v)`` so its derivatives are
exact, and only the inverse depth ``w = 1 / z`` is differentiated with a 3x3
Sobel operator. Writing ``q = (w_u, w_v, w - u w_u - v w_v)`` (the local
affine model ``w ~ q . (u, v, 1)``), the algebra gives

    P_u x P_v = (K^T q) / w^3,

so the normal is ``-K^T q`` normalised. Why this form:

- it is *exact on planes*: the inverse depth of a plane is affine in pixel
  coordinates, and a Sobel derivative of an affine function is exact, whereas
  Sobel on the points (``1/w`` times an affine ray) is only approximate;
- it is *scale invariant* and sane for any depth unit: we use
  ``q / w``, i.e. relative gradients of the inverse depth, which do not change
  when the depth is multiplied by a constant and never form products of large
  depths (no overflow or cancellation for depths of 1e6);
- it is *oriented by construction*: ``n . r = -1 / |K^T q / w| < 0`` for every
  pixel, so the normal always faces the viewing ray, with no data-dependent
  sign flip;
- disparity is already an inverse depth, so :func:`normals_from_disparity`
  never divides by a tiny disparity.

Orientation, precisely: the normal satisfies ``n . P < 0`` (it faces the
camera along the viewing ray). This implies ``n_z <= 0`` except for surfaces
seen at grazing angles away from the optical axis, where the camera-facing
normal can have a small positive ``n_z``. Flipping by the sign of ``n_z``
instead would make the normal of a level ground plane (``n_z ~ 0``) flip
randomly with noise, and two noisy estimates of the same ground would then
disagree by ~180 degrees.

kornia's ``kornia.geometry.depth.depth_to_normals`` returns
``normalize(P_u x P_v)`` (Sobel on the points, replicate border), which points
*away* from the camera (a fronto-parallel plane gives ``(0, 0, 1)``); in the
interior of a smooth surface our normals equal the negation of kornia's.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .conventions import spread_cells

__all__ = [
    "depth_from_disparity",
    "unproject",
    "normals_from_depth",
    "normals_from_disparity",
    "normal_angle_deg",
    "plane_grid",
    "PlaneComparison",
    "compare_local_planes",
    "local_plane_normals",
]

# cv2.Sobel(ksize=3) sums to 8x the central-difference derivative.
_SOBEL_SCALE = 1.0 / 8.0
_KERNEL_3X3 = np.ones((3, 3), np.uint8)
_ONES_1X3 = np.ones((1, 3), np.float32)


# ---------------------------------------------------------------- input checks


def _check_map(name: str, arr: np.ndarray, min_size: int = 1) -> np.ndarray:
    """Return ``arr`` as a float32 ``(H, W)`` array or raise a clear error."""
    if not isinstance(arr, np.ndarray):
        raise TypeError(f"{name} must be a numpy array, got {type(arr).__name__}")
    if arr.ndim != 2:
        raise ValueError(f"{name} must be (H, W), got shape {arr.shape}")
    if arr.shape[0] < min_size or arr.shape[1] < min_size:
        raise ValueError(f"{name} must be at least {min_size}x{min_size}, got shape {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise TypeError(f"{name} must be a real-valued array, got dtype {arr.dtype}")
    return np.asarray(arr, dtype=np.float32)


def _check_intrinsics(K: np.ndarray) -> np.ndarray:
    """Return ``K`` as float64 ``(3, 3)`` or raise: finite, ``fx, fy > 0``,
    last row ``(0, 0, 1)``, ``K[1, 0] == 0`` (skew ``K[0, 1]`` is allowed)."""
    K = np.asarray(K)
    if K.shape != (3, 3):
        raise ValueError(f"K must be (3, 3), got shape {K.shape}")
    if not np.issubdtype(K.dtype, np.number):
        raise TypeError(f"K must be numeric, got dtype {K.dtype}")
    K = K.astype(np.float64)
    if not np.all(np.isfinite(K)):
        raise ValueError(f"K must be finite, got\n{K}")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(f"K must have positive focal lengths, got fx={K[0, 0]}, fy={K[1, 1]}")
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise ValueError(f"K must be upper-triangular with K[2] = (0, 0, 1), got\n{K}")
    return K


def _check_sigma(smoothing_sigma: float) -> float:
    sigma = float(smoothing_sigma)
    if not (np.isfinite(sigma) and sigma >= 0):
        raise ValueError(f"smoothing_sigma must be a finite number >= 0, got {smoothing_sigma}")
    return sigma


# ---------------------------------------------------------------- public API


def depth_from_disparity(disparity: np.ndarray, focal_px: float, baseline: float = 1.0) -> np.ndarray:
    """Depth ``z = focal_px * baseline / disparity``.

    Args:
        disparity: ``(H, W)`` disparity in pixels; ``NaN``/``inf``/``<= 0`` is
            unknown.
        focal_px: horizontal focal length ``fx`` in pixels of the same image.
        baseline: stereo baseline in the unit wanted for the depth. A global
            scale does not change normals, so ``1.0`` is fine when unknown.

    Returns:
        ``float32 (H, W)`` depth, ``NaN`` where the disparity is unknown.

    Example:
        >>> depth_from_disparity(np.array([[2.0, 0.0]]), focal_px=100.0, baseline=0.5)
        array([[25., nan]], dtype=float32)
    """
    d = _check_map("disparity", disparity)
    if not (np.isfinite(focal_px) and focal_px > 0):
        raise ValueError(f"focal_px must be a finite number > 0, got {focal_px}")
    if not (np.isfinite(baseline) and baseline > 0):
        raise ValueError(f"baseline must be a finite number > 0, got {baseline}")
    valid = np.isfinite(d) & (d > 0)
    depth = np.full(d.shape, np.nan, dtype=np.float32)
    np.divide(np.float32(focal_px * baseline), d, out=depth, where=valid)
    return depth


def unproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame 3D point of every pixel: ``P = depth * K^-1 (u, v, 1)``.

    Args:
        depth: ``(H, W)`` depth along the optical axis; ``NaN`` propagates.
        K: ``(3, 3)`` intrinsics in pixels of this image.

    Returns:
        ``float32 (H, W, 3)`` points ``(x, y, z)``; ``z`` equals ``depth``.

    Example:
        >>> K = np.array([[100.0, 0, 1], [0, 100.0, 0], [0, 0, 1]])
        >>> unproject(np.full((1, 3), 2.0, np.float32), K)[0, 2]
        array([0.02, 0.  , 2.  ], dtype=float32)
    """
    z = _check_map("depth", depth)
    K = _check_intrinsics(K)
    h, w = z.shape
    Ki = np.linalg.inv(K)
    u = np.arange(w, dtype=np.float64)[None, :]
    v = np.arange(h, dtype=np.float64)[:, None]
    points = np.empty((h, w, 3), dtype=np.float32)
    points[..., 0] = (Ki[0, 0] * u + Ki[0, 1] * v + Ki[0, 2]) * z
    points[..., 1] = (Ki[1, 1] * v + Ki[1, 2]) * z
    points[..., 2] = z
    return points


def normals_from_depth(depth: np.ndarray, K: np.ndarray, smoothing_sigma: float = 0.0) -> np.ndarray:
    """Surface normals of a depth map (Sobel 3x3 tangents, cross product).

    See the module docstring for the formulation (Sobel on the inverse depth,
    exact ray derivatives), which equals the cross product of the Sobel
    tangents of the unprojected points on smooth surfaces and is exact on
    planes.

    Args:
        depth: ``(H, W)`` depth along the optical axis, any unit, ``H, W >= 3``;
            ``NaN``, ``inf`` and ``<= 0`` are unknown.
        K: ``(3, 3)`` intrinsics in pixels of this image.
        smoothing_sigma: standard deviation in pixels of an optional Gaussian
            pre-smoothing of the *inverse* depth (0 = off). Inverse depth is
            affine on planes, so smoothing it keeps planes exactly planar; it
            is a normalised convolution (unknown pixels get weight 0 and stay
            unknown) so holes do not bleed into their neighbours.

    Returns:
        ``float32 (H, W, 3)`` unit normals facing the camera (``n . P < 0``);
        ``NaN`` (all three channels) at every pixel whose 3x3 neighbourhood
        contains an unknown pixel or leaves the image (so the 1-pixel image
        border is always ``NaN``).

    Example:
        >>> K = np.array([[500.0, 0, 15.5], [0, 500.0, 11.5], [0, 0, 1]])
        >>> n = normals_from_depth(np.full((24, 32), 3.0, np.float32), K)
        >>> bool(np.allclose(n[12, 16], [0.0, 0.0, -1.0]))
        True
    """
    z = _check_map("depth", depth, min_size=3)
    K = _check_intrinsics(K)
    sigma = _check_sigma(smoothing_sigma)
    valid = np.isfinite(z) & (z > 0)
    inv = np.zeros(z.shape, dtype=np.float32)
    np.divide(np.float32(1.0), z, out=inv, where=valid)
    return _normals_from_inverse_depth(inv, valid, K, sigma)


def normals_from_disparity(disparity: np.ndarray, K: np.ndarray, smoothing_sigma: float = 0.0) -> np.ndarray:
    """Normals of a disparity map; equal (up to float rounding) to
    ``normals_from_depth(depth_from_disparity(disparity, K[0, 0]), K, smoothing_sigma)``.

    Disparity is proportional to inverse depth, which is what the normal
    computation differentiates, so it is used directly (no division).

    Args:
        disparity: ``(H, W)`` disparity in pixels, ``H, W >= 3``; ``NaN``,
            ``inf`` and ``<= 0`` are unknown.
        K: ``(3, 3)`` intrinsics of the image the disparity belongs to.
        smoothing_sigma: as in :func:`normals_from_depth` (smooths the
            disparity, which tames its quantisation steps).

    Returns:
        ``float32 (H, W, 3)``, as :func:`normals_from_depth`.
    """
    d = _check_map("disparity", disparity, min_size=3)
    K = _check_intrinsics(K)
    sigma = _check_sigma(smoothing_sigma)
    valid = np.isfinite(d) & (d > 0)
    inv = np.where(valid, d, np.float32(0.0)).astype(np.float32, copy=False)
    return _normals_from_inverse_depth(inv, valid, K, sigma)


def normal_angle_deg(n1: np.ndarray, n2: np.ndarray) -> np.ndarray:
    """Per-pixel angle between two normal maps, in degrees.

    Args:
        n1, n2: ``(H, W, 3)`` unit normals, ``NaN`` where unknown.

    Returns:
        ``float32 (H, W)`` angle in ``[0, 180]``, ``NaN`` where either normal
        is unknown. The dot product is clipped to ``[-1, 1]`` so rounding in
        unit vectors never yields ``NaN``; the float32 ``arccos`` resolves
        angles to ~0.02 degrees near 0, ample for thresholds of degrees.

    Example:
        >>> a = np.array([[[0.0, 0.0, -1.0]]], np.float32)
        >>> b = np.array([[[0.0, -1.0, 0.0]]], np.float32)
        >>> normal_angle_deg(a, b)
        array([[90.]], dtype=float32)
    """
    for name, n in (("n1", n1), ("n2", n2)):
        if not isinstance(n, np.ndarray):
            raise TypeError(f"{name} must be a numpy array, got {type(n).__name__}")
        if n.ndim != 3 or n.shape[2] != 3:
            raise ValueError(f"{name} must be (H, W, 3), got shape {n.shape}")
    if n1.shape != n2.shape:
        raise ValueError(f"n1 and n2 must have the same shape, got {n1.shape} and {n2.shape}")
    a = np.ascontiguousarray(n1, dtype=np.float32)
    b = np.ascontiguousarray(n2, dtype=np.float32)
    # cv2 sums the channel products ~2x faster than einsum; NaN propagates.
    dot = cv2.transform(cv2.multiply(a, b), _ONES_1X3)
    np.clip(dot, -1.0, 1.0, out=dot)  # NaN stays NaN
    angle = np.arccos(dot)
    angle *= np.float32(180.0 / np.pi)
    return angle


# ---------------------------------------------------------------- internals


def _normals_from_inverse_depth(inv: np.ndarray, valid: np.ndarray, K: np.ndarray, sigma: float) -> np.ndarray:
    """Core of the normal computation.

    Args:
        inv: float32 ``(H, W)`` inverse depth (any positive scale), 0 where
            unknown.
        valid: bool ``(H, W)``, where ``inv`` is known.
        K: float64 ``(3, 3)``, already checked.
        sigma: Gaussian pre-smoothing in pixels, 0 = off.

    Returns:
        float32 ``(H, W, 3)`` camera-facing unit normals, NaN where unknown.
    """
    h, w = inv.shape
    if sigma > 0:
        # Normalised convolution; outside the image counts as unknown.
        weight = valid.astype(np.float32)
        num = cv2.GaussianBlur(inv, (0, 0), sigma, borderType=cv2.BORDER_CONSTANT)
        den = cv2.GaussianBlur(weight, (0, 0), sigma, borderType=cv2.BORDER_CONSTANT)
        # den > 0 wherever valid (the centre tap has positive weight).
        inv = np.divide(num, den, out=np.zeros_like(num), where=valid)

    # Relative gradients g = grad(w) / w (per pixel): unit-free, so the result
    # does not depend on the depth's scale. The border mode is irrelevant
    # because border pixels are marked unknown below.
    gu = cv2.Sobel(inv, cv2.CV_32F, 1, 0, ksize=3, scale=_SOBEL_SCALE, borderType=cv2.BORDER_REPLICATE)
    gv = cv2.Sobel(inv, cv2.CV_32F, 0, 1, ksize=3, scale=_SOBEL_SCALE, borderType=cv2.BORDER_REPLICATE)
    # In-place arithmetic throughout: at this frame size fresh temporaries
    # cost as much (page faults) as the arithmetic itself.
    with np.errstate(divide="ignore", invalid="ignore"):  # inf/NaN only at unknown pixels, masked below
        tmp = np.divide(np.float32(1.0), inv)
        gu *= tmp
        gv *= tmp

        fx, skew, cx = (np.float32(x) for x in K[0])
        fy, cy = np.float32(K[1, 1]), np.float32(K[1, 2])
        du = np.arange(w, dtype=np.float32)[None, :] - cx  # (1, W)
        dv = np.arange(h, dtype=np.float32)[:, None] - cy  # (H, 1)

        # n = -K^T (g_u, g_v, 1 - u g_u - v g_v), i.e. -(P_u x P_v) up to a positive factor.
        nz = np.multiply(gu, du)
        nz += np.multiply(gv, dv, out=tmp)
        nz -= np.float32(1.0)
        ny = gv
        ny *= -fy
        if skew != 0:
            ny -= np.multiply(gu, skew, out=tmp)
        nx = gu
        nx *= -fx

    # |n| >= |n . r| / |r| > 0 because n . r = -1, so the division is safe.
    scale = cv2.magnitude(nx, ny)
    cv2.magnitude(scale, nz, scale)
    np.divide(np.float32(1.0), scale, out=scale)

    # Unknown wherever the 3x3 neighbourhood has an unknown pixel or leaves the image.
    unknown = cv2.dilate(
        (~valid).view(np.uint8), _KERNEL_3X3, borderType=cv2.BORDER_CONSTANT, borderValue=1
    ).view(bool)
    np.copyto(scale, np.float32(np.nan), where=unknown)  # NaN then reaches all 3 channels
    normals = np.empty((h, w, 3), dtype=np.float32)
    np.multiply(nx, scale, out=normals[..., 0])
    np.multiply(ny, scale, out=normals[..., 1])
    np.multiply(nz, scale, out=normals[..., 2])
    return normals


# ---------------------------------------------------------------- local plane fits

# A cell's window must hold at least this share of supported pixels, and
# their spread must not be degenerate (a line of pixels fixes no plane):
# 4 det(C) / tr(C)^2 of the positions' covariance C, 1 for an isotropic
# spread, 0 for a line.
_MIN_SUPPORT = 0.25
_MIN_ISOTROPY = 0.2


def plane_grid(window_px: int) -> tuple[int, int]:
    """``(cell_px, radius_cells)`` of the local plane fit for a requested
    window: cells of ``round(window_px / 7)`` px (at least 1) and the window
    rounded to an odd number ``2 * radius_cells + 1`` of cells. The effective
    window is ``cell_px * (2 * radius_cells + 1)`` px (28 -> 4 px cells, 7x7
    cells, 28 px).

    >>> plane_grid(28), plane_grid(5)
    ((4, 3), (1, 2))
    """
    window = int(window_px)
    if window != window_px or window < 3:
        raise ValueError(f"window_px must be an integer >= 3, got {window_px}")
    cell = max(1, round(window / 7))
    radius = max(1, round((window / cell - 1) / 2))
    return cell, radius


@dataclass(frozen=True, eq=False)  # arrays: compare fields explicitly
class PlaneComparison:
    """Teacher and mono local planes compared, one value per cell.

    Every quantity is constant over a ``cell_px`` x ``cell_px`` cell of the
    fit (pixel ``(y, x)`` takes cell ``(y // cell_px, x // cell_px)``), so the
    comparison is kept per cell; the ``*_deg``/``*_px`` properties give the
    per-pixel (full-resolution) maps on demand. Curation quantises the cells
    directly (:meth:`stereo_data_engine.masks.PlaneCodes.from_cells`): the
    full-resolution maps are never built on its path.

    Attributes:
        angle_cells: ``float32 (Hc, Wc)``, ``Hc = ceil(H / cell_px)``: angle
            between the two planes' normals in degrees, ``NaN`` where the
            cell's plane is unknown.
        deviation_cells: ``float32 (Hc, Wc)`` how far apart the two planes
            tilt over the window: ``R * |grad d_teacher - grad d_mono|`` with
            ``R`` half the effective window, in disparity px; ``NaN`` unknown.
        residual_cells: ``float32 (Hc, Wc)`` how differently the two maps
            depart from their planes in the cell: ``|r_teacher - r_mono|``
            with ``r`` the cell's mean minus its window's plane, in disparity
            px; ``NaN`` where unknown. A labelled blob, strip or caption whose
            disparity is off by a few px from the surface around it moves
            ``r_teacher`` but not ``r_mono``, even when its normal looks right
            (a constant offset on a fronto-parallel surface).
        known_cells: ``bool (Hc, Wc)``, both planes known (same support).
        shape: ``(H, W)`` of the maps compared.
        cell_px, window_px: the fit's grid (see :func:`plane_grid`).
    """

    angle_cells: np.ndarray
    deviation_cells: np.ndarray
    residual_cells: np.ndarray
    known_cells: np.ndarray
    shape: tuple[int, int]
    cell_px: int
    window_px: int

    def _full(self, cells: np.ndarray) -> np.ndarray:
        return spread_cells(cells, self.cell_px, self.shape)

    @property
    def angle_deg(self) -> np.ndarray:
        """``float32 (H, W)``: :attr:`angle_cells` per pixel."""
        return self._full(self.angle_cells)

    @property
    def deviation_px(self) -> np.ndarray:
        """``float32 (H, W)``: :attr:`deviation_cells` per pixel."""
        return self._full(self.deviation_cells)

    @property
    def residual_px(self) -> np.ndarray:
        """``float32 (H, W)``: :attr:`residual_cells` per pixel."""
        return self._full(self.residual_cells)

    @property
    def known(self) -> np.ndarray:
        """``bool (H, W)``: :attr:`known_cells` per pixel."""
        return self._full(self.known_cells)


def compare_local_planes(
    disparity: np.ndarray,
    mono_disparity: np.ndarray,
    K: np.ndarray,
    *,
    window_px: int,
    exclude: np.ndarray | None = None,
) -> PlaneComparison:
    """Fit a plane to the teacher disparity and one to the aligned mono
    disparity around every cell, over the same pixels, and compare them.

    Why local plane fits: a 3x3 Sobel derivative of SGBM's disparity sees its
    1/16 px steps and its spatially correlated matching noise (~0.3-0.4 px,
    correlated over ~10 px), so per-pixel normals of correct labels disagree
    with an exact mono by tens of degrees. A weighted least-squares plane
    ``d ~ a + b (u - u0) + c (v - v0)`` over a window is exact on planes (both
    maps are inverse depths, affine on planes), averages the noise, and ignores
    holes instead of blurring them in (normalised convolution of first order).
    Both maps are fitted on the same support (``teacher valid & mono valid &
    ~exclude``), so a window straddling an occlusion edge mixes the same
    surfaces in both fits and only a real disagreement of shape remains.

    How (cheap: ~2 full-resolution passes per map): pixels are pooled into
    ``cell_px`` cells (count, centroid and mean value of the supported pixels;
    the mean of an affine function is its value at the centroid, so planes
    stay exact); per cell, the box sums of the cells' moments over the window
    give the plane in closed form (float64, centred); normals follow from the
    plane as in :func:`normals_from_disparity` (``-K^T q`` with ``q`` the
    relative gradient of the inverse depth). The result is constant per cell.

    Args:
        disparity: ``float (H, W)`` teacher disparity, ``NaN``/``<= 0`` unknown.
        mono_disparity: ``float (H, W)`` mono inverse depth in the same units
            (aligned by :func:`stereo_data_engine.align.fit_scale_shift`),
            ``NaN``/``<= 0`` unknown.
        K: ``(3, 3)`` intrinsics of the image.
        window_px: window side in px (see :func:`plane_grid`).
        exclude: optional ``bool (H, W)`` left out of both fits (sky).

    Returns:
        :class:`PlaneComparison`. A cell is unknown when under 25% of its
        window is supported, the supported pixels are nearly collinear, or a
        fitted value is ``<= 0``.
    """
    d = _check_map("disparity", disparity, min_size=3)
    m = _check_map("mono_disparity", mono_disparity, min_size=3)
    if d.shape != m.shape:
        raise ValueError(f"disparity {d.shape} and mono_disparity {m.shape} differ in shape")
    K = _check_intrinsics(K)
    cell, radius = plane_grid(window_px)
    # In place: each full-resolution temporary costs as much as the test.
    support = np.isfinite(d)
    support &= d > 0
    support &= np.isfinite(m)
    support &= m > 0
    if exclude is not None:
        if not isinstance(exclude, np.ndarray) or exclude.dtype != bool or exclude.shape != d.shape:
            raise ValueError(f"exclude must be a bool array of shape {d.shape}")
        np.greater(support, exclude, out=support)  # support & ~exclude, in one pass
    grid = _PlaneGrid(support, cell, radius)
    pt = grid.fit(d)
    pm = grid.fit(m)
    known = grid.ok & (pt[0] > 0) & (pm[0] > 0)
    nt = grid.normal_components(*pt[:3], K)
    nm = grid.normal_components(*pm[:3], K)
    # Dot products in float32, x + y first, then z: the sum einsum("ijk,ijk->ij")
    # of the stacked normals forms (up to the sign of a zero dot product,
    # whose angle is 90 degrees either way), without stacking them.
    angle = nt[0] * nm[0]
    angle += nt[1] * nm[1]
    angle += nt[2] * nm[2]
    np.clip(angle, -1.0, 1.0, out=angle)
    np.arccos(angle, out=angle)
    np.degrees(angle, out=angle)
    half = 0.5 * cell * (2 * radius + 1)
    deviation = _scaled_hypot_float32(pt[1] - pm[1], pt[2] - pm[2], half)
    residual = np.abs(pt[3] - pm[3]).astype(np.float32)
    unknown = ~known
    for cells in (angle, deviation, residual):
        cells[unknown] = np.nan
    return PlaneComparison(
        angle_cells=angle, deviation_cells=deviation, residual_cells=residual, known_cells=known,
        shape=d.shape, cell_px=cell, window_px=cell * (2 * radius + 1),
    )


def local_plane_normals(inverse_depth: np.ndarray, K: np.ndarray, *, window_px: int) -> np.ndarray:
    """Normals of local plane fits of an inverse depth (or disparity), the
    teacher side of :func:`compare_local_planes` on its own support.

    Args:
        inverse_depth: ``(H, W)`` inverse depth or disparity, ``NaN``/``<= 0``
            unknown.
        K: ``(3, 3)`` intrinsics.
        window_px: see :func:`plane_grid`.

    Returns:
        ``float32 (H, W, 3)`` camera-facing unit normals, constant per cell,
        ``NaN`` where the cell's plane is unknown.
    """
    d = _check_map("inverse_depth", inverse_depth, min_size=3)
    K = _check_intrinsics(K)
    cell, radius = plane_grid(window_px)
    grid = _PlaneGrid(np.isfinite(d) & (d > 0), cell, radius)
    planes = grid.fit(d)
    n = grid.normals(*planes[:3], K)
    n[~(grid.ok & (planes[0] > 0))] = np.nan
    h, w = d.shape
    return grid.upsample(n, h, w)


def _scaled_hypot_float32(x: np.ndarray, y: np.ndarray, scale: float) -> np.ndarray:
    """``(scale * np.hypot(x, y)).astype(np.float32)``, bit for bit, at about
    half the cost (libm's hypot takes up to ~20 ns a value): float64 ``x, y``
    of one shape, ``0 < scale < 1e90``.

    ``scale * sqrt(x*x + y*y)`` is within 2^-50 (relative) of ``scale *
    hypot`` unless the squares overflow (checked) or underflow (then both
    round to float32 zero), and rounding is monotonic: where ``v (1 - 2^-40)``
    and ``v (1 + 2^-40)`` round to the same float32, so does the hypot.
    The rare values near a float32 rounding boundary (a few in 10^5),
    and non-finite ones, take ``np.hypot``."""
    with np.errstate(over="ignore", invalid="ignore"):
        squares = x * x
        squares += y * y
        v = np.sqrt(squares)
        v *= scale
        out = (v * (1.0 + 2.0**-40)).astype(np.float32)
        lower = (v * (1.0 - 2.0**-40)).astype(np.float32)
        redo = ~((out == lower) & (squares < 1e280))  # NaN fails both
    if redo.any():
        out[redo] = (scale * np.hypot(x[redo], y[redo])).astype(np.float32)
    return out


def _cell_sums(mask: np.ndarray, cell: int, *weights: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per ``cell`` x ``cell`` block of a 0/1 ``uint8 (R * cell, C * cell)``
    mask and per float32 ``(cell,)`` weight vector ``wt``: ``sum(wt[column
    in block])`` over its set pixels, ``float32 (C, R)`` (transposed), exact
    while below 2^23."""
    rows, cols = mask.shape[0] // cell, mask.shape[1] // cell
    # The big step on uint8, row blocks (no overflow: a column holds <= cell set pixels).
    by_column = np.add.reduce(mask.reshape(rows, cell, -1), axis=1, dtype=np.min_scalar_type(cell))  # (R, C*cell)
    by_column = cv2.transpose(by_column).reshape(cols, cell, rows).astype(np.float32)
    return tuple(wt @ by_column for wt in weights)


class _PlaneGrid:
    """Cell moments of one support mask; :meth:`fit` fits planes of any map
    on it. Coordinates are full-resolution pixels, float64 throughout the
    (small) cell grid."""

    def __init__(self, support: np.ndarray, cell: int, radius: int) -> None:
        h, w = support.shape
        self.cell, self.radius = cell, radius
        self.hc, self.wc = -(-h // cell), -(-w // cell)
        self.support = support
        self.support_u8 = support.view(np.uint8)
        count, sum_ox, sum_oy = self._support_moments()  # supported pixels per cell, their summed offsets
        inv_count = np.divide(1.0, count, out=np.zeros_like(count), where=count > 0)
        self.count = count
        self.inv_count = inv_count
        self.xc = (np.arange(self.wc) * cell + (cell - 1) / 2)[None, :]  # cell centres
        self.yc = (np.arange(self.hc) * cell + (cell - 1) / 2)[:, None]
        x = self.xc + sum_ox * inv_count  # centroid of the supported pixels
        y = self.yc + sum_oy * inv_count
        # Window sums, positions relative to each window's centre cell
        # (small numbers: no cancellation): sum_i n_i (x_i - x0)^k ...
        x_rel, y_rel = x - self.xc, y - self.yc  # centroid offsets inside the cell
        self.x_rel, self.y_rel = x_rel, y_rel
        self.k = 2 * radius + 1
        box = self._box
        # sum n (x_i - x0) = sum n x_rel + sum n (xc_i - x0): the second term
        # is a ramp filter of n, done with a separable kernel.
        ramp = (np.arange(self.k, dtype=np.float64) - radius) * cell
        ones = np.ones(self.k)
        sep = lambda a, kx, ky: cv2.sepFilter2D(a, cv2.CV_64F, kx, ky, borderType=cv2.BORDER_CONSTANT)  # noqa: E731
        n = count
        self._sep, self._ramp, self._ones = sep, ramp, ones
        self.nx_rel, self.ny_rel = n * x_rel, n * y_rel
        self.S = box(n)
        self.Sx = box(self.nx_rel) + sep(n, ramp, ones)
        self.Sy = box(self.ny_rel) + sep(n, ones, ramp)
        self.Sxx = (box(self.nx_rel * x_rel) + 2 * sep(self.nx_rel, ramp, ones) + sep(n, ramp * ramp, ones))
        self.Syy = (box(self.ny_rel * y_rel) + 2 * sep(self.ny_rel, ones, ramp) + sep(n, ones, ramp * ramp))
        self.Sxy = (box(self.nx_rel * y_rel) + sep(self.nx_rel, ones, ramp) + sep(self.ny_rel, ramp, ones)
                    + sep(n, ramp, ramp))
        with np.errstate(invalid="ignore", divide="ignore"):
            inv_s = np.divide(1.0, self.S, out=np.zeros_like(self.S), where=self.S > 0)
            self.mx, self.my = self.Sx * inv_s, self.Sy * inv_s
            cxx = self.Sxx * inv_s - self.mx**2
            cyy = self.Syy * inv_s - self.my**2
            cxy = self.Sxy * inv_s - self.mx * self.my
            det = cxx * cyy - cxy * cxy
            iso = 4.0 * det / np.maximum((cxx + cyy) ** 2, 1e-300)
        self.inv_s, self.cxx, self.cyy, self.cxy = inv_s, cxx, cyy, cxy
        self.inv_det = np.divide(1.0, det, out=np.zeros_like(det), where=det > 0)
        full = float(self.k * cell) ** 2
        self.ok = (self.S >= _MIN_SUPPORT * full) & (iso >= _MIN_ISOTROPY) & (count > 0)

    def _pad(self, a: np.ndarray) -> np.ndarray:
        """``a`` (H, W) padded with zeros to whole cells, (hc * cell, wc * cell)."""
        h, w = a.shape
        H, W = self.hc * self.cell, self.wc * self.cell
        if (H, W) != (h, w):
            a = cv2.copyMakeBorder(a, 0, H - h, 0, W - w, cv2.BORDER_CONSTANT, value=0)
        return a

    def _pool(self, a: np.ndarray) -> np.ndarray:
        """float64 (hc, wc) per-cell sums of a float32 (H, W) map."""
        a = self._pad(a)
        if self.cell == 1:
            return a.astype(np.float64)
        mean = cv2.resize(a, (self.wc, self.hc), interpolation=cv2.INTER_AREA)  # exact block means
        return self._from_means(mean)

    def _from_means(self, mean: np.ndarray) -> np.ndarray:
        """float64 cell sums from float32 block means (``_pool``'s rounding)."""
        return mean.astype(np.float64) * float(self.cell * self.cell)

    def _support_moments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``_pool`` of the support's weight ``w`` (0/1) and of ``w * ox``,
        ``w * oy`` (a pixel's offset from its cell centre): float64 (hc, wc).

        These sums are integers and half-integers below 2^23 (cells under
        203 px), exact in float32 in any order, so they are counted on the
        uint8 mask (summed over each cell's rows, then, transposed, weighted
        and summed over its columns) instead of pooling three float32 maps,
        and then rounded like ``_pool``'s float32 block means
        (``sum * float32(1 / cell^2)``, as cv2's INTER_AREA): the same float64
        values at under a third of the cost (0.7 ms less per 540x960 frame)."""
        cell = self.cell
        mask = self._pad(self.support_u8)
        off = np.arange(cell, dtype=np.float32) - np.float32((cell - 1) / 2)
        count_t, sum_ox_t = _cell_sums(mask, cell, np.ones(cell, np.float32), off)  # (wc, hc)
        (sum_oy,) = _cell_sums(cv2.transpose(mask), cell, off)  # (hc, wc): the same on the transpose
        sums = (cv2.transpose(count_t), cv2.transpose(sum_ox_t), sum_oy)
        if cell == 1:
            return tuple(a.astype(np.float64) for a in sums)
        mean_scale = np.float32(1.0) / np.float32(cell * cell)  # float32 division, as cv2's 1.f / area
        return tuple(self._from_means(a * mean_scale) for a in sums)

    def _box(self, a: np.ndarray) -> np.ndarray:
        return cv2.boxFilter(a, cv2.CV_64F, (self.k, self.k), normalize=False, borderType=cv2.BORDER_CONSTANT)

    def fit(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Planes of ``values`` on the support: ``(a, b, c, r)`` float64
        ``(hc, wc)``: value at the cell centre, gradients per px, and the
        residual of the cell's own mean against its window's plane (at the
        cell's centroid)."""
        values = np.ascontiguousarray(values, dtype=np.float32)
        vals = cv2.copyTo(values, self.support_u8)  # values on the support, 0 elsewhere (np.where at 1/5 the cost)
        nv = self._pool(vals)  # sum of values per cell = n_i * mean_i
        box, sep, ramp, ones = self._box, self._sep, self._ramp, self._ones
        Sd = box(nv)
        dmean = nv * self.inv_count
        Sxd = box(self.nx_rel * dmean) + sep(nv, ramp, ones)
        Syd = box(self.ny_rel * dmean) + sep(nv, ones, ramp)
        md = Sd * self.inv_s
        cxd = Sxd * self.inv_s - self.mx * md
        cyd = Syd * self.inv_s - self.my * md
        b = (self.cyy * cxd - self.cxy * cyd) * self.inv_det
        c = (self.cxx * cyd - self.cxy * cxd) * self.inv_det
        a = md - b * self.mx - c * self.my  # at the window centre (x - x0 = 0)
        r = dmean - (a + b * self.x_rel + c * self.y_rel)
        return a, b, c, r

    def normals(self, a: np.ndarray, b: np.ndarray, c: np.ndarray, K: np.ndarray) -> np.ndarray:
        """float32 (hc, wc, 3) camera-facing unit normals of the planes (see
        the module docstring: ``-K^T q`` with ``q`` the relative gradient)."""
        return np.stack(self.normal_components(a, b, c, K), axis=-1)

    def normal_components(self, a: np.ndarray, b: np.ndarray, c: np.ndarray, K: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The x, y, z components of :meth:`normals`, float32 (hc, wc) each."""
        inv_a = np.divide(1.0, a, out=np.full_like(a, np.nan), where=a > 0)
        gu, gv = b * inv_a, c * inv_a
        fx, skew, cx = K[0]
        fy, cy = K[1, 1], K[1, 2]
        n0 = -fx * gu
        n1 = -fy * gv - skew * gu
        n2 = gu * (self.xc - cx) + gv * (self.yc - cy) - 1.0
        # The norm by components (the same sum, in the same order, as
        # np.linalg.norm over the last axis, which numpy reduces element by
        # element when that axis has length 3: half this function's time).
        norm = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
        return tuple((comp / norm).astype(np.float32) for comp in (n0, n1, n2))

    def upsample(self, a: np.ndarray, h: int, w: int) -> np.ndarray:
        """Each pixel gets its cell's value."""
        return spread_cells(a, self.cell, (h, w))
