"""Ray casting of both eyes: images plus exact disparity, depth, normals, sky and fooled-region masks.

:func:`render_frame` ray-casts both eyes of a :class:`~.scene.Scene` with numpy
(one vectorised pass per surface, no per-pixel Python) and returns the images
together with the exact left disparity ``f * B / Z``. The right eye sits
``baseline_m`` along the left camera's +x axis, so
``disparity = x_left - x_right = f * B / Z > 0``. There is no anti-aliasing of
silhouettes (edges are single-sample, identical rule in both eyes).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np

from .scene import CameraPose, FoolKind, PlanePatch, Scene, SkyGradient, Subtitle
from .textures import sample_atlas, texture_atlas

# Rays hitting a surface closer than this (metres) are ignored.
_NEAR_M = 1e-3


@dataclass(frozen=True, eq=False)
class RenderedFrame:
    """One stereo frame with exact ground truth for the left view.

    left, right:        uint8 (H, W, 3) RGB (caption drawn on both).
    disparity_gt:       float32 (H, W), ``f * B / Z`` of the left view, 0 in sky.
    disparity_right_gt: float32 (H, W), the same for the right view (right
                        pixels; ``x_left - x_right``), for occlusion tests.
    depth_gt:           float32 (H, W), z of the left camera, ``inf`` in sky.
    normals_gt:         float32 (H, W, 3), unit normals in the left camera frame,
                        oriented towards the camera along the viewing ray
                        (``n . ray < 0``; this is ``n_z <= 0`` except on
                        surfaces seen obliquely near the image border), NaN in sky.
    sky_gt:             bool (H, W), rays of the left eye that hit nothing.
    fooled:             bool (H, W), ``fooled_kind != FoolKind.NONE``.
    fooled_kind:        uint8 (H, W), :class:`FoolKind` codes (the caption wins
                        over the surface behind it).
    surface_id:         int16 (H, W), index into ``Scene.patches``, -1 for sky.
    surface_id_right:   int16 (H, W), the same for the right view.
    """

    left: np.ndarray
    right: np.ndarray
    disparity_gt: np.ndarray
    disparity_right_gt: np.ndarray
    depth_gt: np.ndarray
    normals_gt: np.ndarray
    sky_gt: np.ndarray
    fooled: np.ndarray
    fooled_kind: np.ndarray
    surface_id: np.ndarray
    surface_id_right: np.ndarray
    K: np.ndarray
    baseline_m: float
    pose: CameraPose
    time_s: float
    blur_px: int = 0


@dataclass(frozen=True, eq=False)
class _EyeRender:
    color: np.ndarray  # float32 (H, W, 3) 0..1
    depth: np.ndarray  # float32 (H, W), inf where nothing is hit
    surface_id: np.ndarray  # int16 (H, W)


def render_frame(scene: Scene, t: float) -> RenderedFrame:
    """Ray-cast both eyes of ``scene`` at time ``t`` (seconds along the
    trajectory). Deterministic: the same scene and ``t`` give the same bytes.

    Cost: one vectorised intersection per surface and eye (restricted to the
    surface's bounding box in the image when it is entirely in front of the
    camera) and one texture lookup per pixel.
    """
    rig = scene.rig
    pose = scene.trajectory.pose(t)
    rot, c_left = pose.rotation, pose.center
    c_right = c_left + rig.baseline_m * rot[:, 0]

    # Per-surface constants shared by both eyes: normal oriented towards the
    # left eye (the rig never straddles a surface) and its Lambert factor.
    light = np.asarray(scene.light.towards_light, float)
    light /= np.linalg.norm(light)
    normals_w, shade = [], []
    for patch in scene.patches:
        n = patch.normal
        if n @ (c_left - np.asarray(patch.center)) < 0:
            n = -n
        normals_w.append(n)
        shade.append(scene.light.ambient + (1 - scene.light.ambient) * max(0.0, float(n @ light)))

    left = _render_eye(scene, rot, c_left, shade)
    right = _render_eye(scene, rot, c_right, shade)

    fb = rig.focal_px * rig.baseline_m
    # float64 division, then one rounding: disparity is f*B/Z of the stored Z.
    disparity = (fb / left.depth.astype(np.float64)).astype(np.float32)
    disparity_right = (fb / right.depth.astype(np.float64)).astype(np.float32)
    sky = left.surface_id < 0

    # Normal table indexed by surface_id + 1 (row 0 = sky = NaN).
    table = np.full((len(scene.patches) + 1, 3), np.nan, np.float32)
    if scene.patches:
        table[1:] = (np.stack(normals_w) @ rot).astype(np.float32)  # world -> camera: R^T n
    normals = table[left.surface_id.astype(np.intp) + 1]

    fool_table = np.array([0] + [int(p.fool) for p in scene.patches], np.uint8)
    fooled_kind = fool_table[left.surface_id.astype(np.intp) + 1]

    left_u8, right_u8 = _to_uint8(left.color), _to_uint8(right.color)
    if scene.subtitle is not None:
        _draw_subtitle(left_u8, right_u8, scene.subtitle)
        x0, y0, x1, y1 = scene.subtitle.pixel_box(rig.width, rig.height)
        fooled_kind[y0:y1, x0:x1] = FoolKind.SUBTITLE

    return RenderedFrame(
        left=left_u8,
        right=right_u8,
        disparity_gt=disparity,
        disparity_right_gt=disparity_right,
        depth_gt=left.depth,
        normals_gt=normals,
        sky_gt=sky,
        fooled=fooled_kind != FoolKind.NONE,
        fooled_kind=fooled_kind,
        surface_id=left.surface_id,
        surface_id_right=right.surface_id,
        K=rig.K,
        baseline_m=rig.baseline_m,
        pose=pose,
        time_s=float(t),
    )


def apply_motion_blur(frame: RenderedFrame, kernel_px: int) -> RenderedFrame:
    """Blur both images with a horizontal box kernel of ``kernel_px`` pixels
    (a fast pan during the exposure); the geometry is unchanged."""
    if kernel_px < 2:
        raise ValueError(f"kernel_px must be >= 2, got {kernel_px}")
    blur = lambda img: cv2.blur(img, (int(kernel_px), 1), borderType=cv2.BORDER_REFLECT)  # noqa: E731
    return replace(frame, left=blur(frame.left), right=blur(frame.right), blur_px=int(kernel_px))


def _render_eye(scene: Scene, rot: np.ndarray, center: np.ndarray, shade: Sequence[float]) -> _EyeRender:
    rig = scene.rig
    h, w = rig.height, rig.width
    k = rig.K
    f = k[0, 0]
    # Ray of pixel (x, y) in camera coordinates is (xs[x], ys[y], 1): with z = 1
    # the ray parameter of a hit is its camera depth Z.
    xs = ((np.arange(w) - k[0, 2]) / f).astype(np.float32)
    ys = ((np.arange(h) - k[1, 2]) / f).astype(np.float32)

    depth = np.full((h, w), np.inf, np.float32)
    surface = np.full((h, w), -1, np.int16)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for i, patch in enumerate(scene.patches):
            win = _image_window(patch, rot, center, k, w, h)
            if win is None:
                continue
            r0, r1, c0, c1 = win
            xw, yw = xs[c0:c1], ys[r0:r1, None]
            origin = np.asarray(patch.center, float)
            n_cam = patch.normal @ rot  # R^T n: dot products with camera rays
            denom = _ray_dot(n_cam, xw, yw)
            z = np.float32(patch.normal @ (origin - center)) / denom
            hit = z > _NEAR_M
            np.logical_and(hit, z < depth[r0:r1, c0:c1], out=hit)
            for axis, extent in ((patch.axis_u, patch.size[0]), (patch.axis_v, patch.size[1])):
                if math.isfinite(extent):
                    a = np.asarray(axis, float)
                    coord = np.float32(a @ (center - origin)) + z * _ray_dot(a @ rot, xw, yw)
                    np.logical_and(hit, np.abs(coord) <= np.float32(extent / 2), out=hit)
            np.copyto(depth[r0:r1, c0:c1], z, where=hit)
            np.copyto(surface[r0:r1, c0:c1], np.int16(i), where=hit)

        # Group pixels by surface with one stable sort (int16 keys: radix sort)
        # instead of one full-image comparison per surface; each group's flat
        # indices come out ascending.
        flat_id = surface.ravel()
        order = np.argsort(flat_id, kind="stable")
        bounds = np.concatenate([[0], np.cumsum(np.bincount(flat_id.astype(np.intp) + 1, minlength=len(shade) + 1))])
        x_flat = np.tile(xs, h)
        y_flat = np.repeat(ys, w)
        color = np.empty((h * w, 3), np.float32)
        for group in range(len(shade) + 1):
            idx = order[bounds[group] : bounds[group + 1]]
            if idx.size == 0:
                continue
            x, y = x_flat[idx], y_flat[idx]
            if group == 0:
                color[idx] = _sky_color(scene.sky, rot, x, y)
            else:
                i = group - 1
                albedo = _shade_surface(scene.patches[i], rot, center, x, y, depth.ravel()[idx], f)
                color[idx] = albedo * np.float32(shade[i])
    return _EyeRender(color.reshape(h, w, 3), depth, surface)


def _ray_dot(vec_cam: np.ndarray, xw: np.ndarray, yw: np.ndarray) -> np.ndarray:
    """``vec . (x, y, 1)`` for a grid (xw: (w,), yw: (h, 1)) or for matching
    1-D arrays of the same length; float32."""
    a, b, c = (np.float32(v) for v in vec_cam)
    return a * xw + (b * yw + c)


def _image_window(
    patch: PlanePatch, rot: np.ndarray, center: np.ndarray, k: np.ndarray, w: int, h: int
) -> tuple[int, int, int, int] | None:
    """``(r0, r1, c0, c1)`` containing every pixel whose ray can hit ``patch``,
    ``None`` if none can. A bounded patch entirely in front of the camera
    projects inside the bounding box of its projected corners."""
    if not patch.bounded:
        return 0, h, 0, w
    cam = (patch.corners() - center) @ rot  # (4, 3) camera coordinates
    if np.all(cam[:, 2] <= _NEAR_M):
        return None
    if np.any(cam[:, 2] <= _NEAR_M):
        return 0, h, 0, w
    px = cam[:, 0] / cam[:, 2] * k[0, 0] + k[0, 2]
    py = cam[:, 1] / cam[:, 2] * k[1, 1] + k[1, 2]
    c0, c1 = max(0, int(np.floor(px.min())) - 1), min(w, int(np.ceil(px.max())) + 2)
    r0, r1 = max(0, int(np.floor(py.min())) - 1), min(h, int(np.ceil(py.max())) + 2)
    if c0 >= c1 or r0 >= r1:
        return None
    return r0, r1, c0, c1


def _shade_surface(
    patch: PlanePatch,
    rot: np.ndarray,
    center: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    z: np.ndarray,
    focal: float,
) -> np.ndarray:
    """Albedo (N, 3) float32 of ``patch`` at the hits of rays ``(x, y, 1)``
    (camera coordinates, 1-D) at depths ``z``."""
    tex = patch.texture
    if tex.kind == "uniform":
        return np.broadcast_to(np.asarray(tex.color_a, np.float32), (x.size, 3))
    origin = np.asarray(patch.center, float)
    s_u = np.float32(np.asarray(patch.axis_u) @ (center - origin)) + z * _ray_dot(np.asarray(patch.axis_u) @ rot, x, y)
    s_v = np.float32(np.asarray(patch.axis_v) @ (center - origin)) + z * _ray_dot(np.asarray(patch.axis_v) @ rot, x, y)
    # Pixel footprint on the surface: area A = Z^2 / (f^2 |n . r|) with
    # r = (x, y, 1) (solid angle of a pixel times distance^2 over the cosine
    # of incidence); its long axis is sqrt(A / cos) with cos = |n . r| / |r|.
    # Filtering for the long axis (as GPUs do without anisotropic filtering)
    # keeps grazing surfaces from aliasing, and aliasing would differ between
    # the eyes.
    # lod = log2(long axis / texel) = 0.5 log2(Z^2 |r| / (f^2 texel^2 (n . r)^2)).
    n_dot = np.maximum(np.abs(_ray_dot(patch.normal @ rot, x, y)), np.float32(1e-6))
    r_norm = np.sqrt(x * x + y * y + np.float32(1))
    lod = np.float32(0.5) * np.log2((z / n_dot) ** 2 * r_norm * np.float32((focal * tex.texel_m) ** -2))
    inv_texel = np.float32(1.0 / tex.texel_m)
    return sample_atlas(texture_atlas(tex), s_u * inv_texel, s_v * inv_texel, lod)


def _sky_color(sky: SkyGradient, rot: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(N, 3) sky colour for camera rays ``(x, y, 1)``, from the elevation of
    the world ray only."""
    up_cam = np.array([0.0, -1.0, 0.0]) @ rot  # world up in camera coordinates
    elevation = _ray_dot(up_cam, x, y) / np.sqrt(x * x + y * y + np.float32(1))
    a = np.clip(elevation / np.float32(sky.full_at), 0.0, 1.0)[:, None]
    horizon, zenith = np.asarray(sky.horizon, np.float32), np.asarray(sky.zenith, np.float32)
    return horizon + (zenith - horizon) * a


def _to_uint8(color: np.ndarray) -> np.ndarray:
    """float32 0..1 (H, W, 3) -> uint8, rounded and saturated (colours are
    non-negative, so the absolute value of convertScaleAbs is a no-op)."""
    return cv2.convertScaleAbs(color, alpha=255.0)


def _draw_subtitle(left: np.ndarray, right: np.ndarray, sub: Subtitle) -> None:
    """Draw the caption in place, at identical pixels in both uint8 images."""
    h, w = left.shape[:2]
    x0, y0, x1, y1 = sub.pixel_box(w, h)
    bw, bh = x1 - x0, y1 - y0
    # Text coverage (anti-aliased) rendered once, shared by both eyes.
    mask = np.zeros((bh, bw), np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    (tw, th), _ = cv2.getTextSize(sub.text, font, 1.0, 2)
    scale = max(0.2, min(0.9 * bw / max(tw, 1), 0.6 * bh / max(th, 1)))
    thickness = max(2, int(round(scale * 2.0)))  # bold, like burned-in captions
    (tw, th), base = cv2.getTextSize(sub.text, font, scale, thickness)
    org = ((bw - tw) // 2, (bh + th) // 2)
    cv2.putText(mask, sub.text, org, font, scale, 255, thickness, cv2.LINE_AA)
    cover = (mask.astype(np.float32) / 255.0)[..., None]
    box_rgb = np.asarray(sub.box_rgb, np.float32) * 255
    text_rgb = np.asarray(sub.text_rgb, np.float32) * 255
    for img in (left, right):
        region = img[y0:y1, x0:x1].astype(np.float32)
        region = region + (box_rgb - region) * np.float32(sub.box_alpha)
        region = region + (text_rgb - region) * cover
        img[y0:y1, x0:x1] = np.clip(region + 0.5, 0, 255).astype(np.uint8)
