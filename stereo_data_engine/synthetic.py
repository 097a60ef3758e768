"""Synthetic stereo clips with exact ground truth: demo data and test inputs.

A :class:`Scene` is a rectified pinhole stereo rig moving along a smooth
:class:`Trajectory` through textured planar surfaces (an infinite ground, a
bounded back wall, a tilted board, boxes whose faces are bounded planes) under
a sky. :func:`render_frame` ray-casts both eyes with numpy (one vectorised pass
per surface, no per-pixel Python) and returns the images together with the
exact left disparity ``f * B / Z``, depth, surface normals, the sky mask and a
mask of the regions built to fool a stereo matcher.

World frame: metres, x right, **y down**, z forward (the camera frame of
:mod:`stereo_data_engine.conventions` at rest); the ground is the plane
``y = 0`` and "up" is ``-y``. The rig's left eye is the reference camera, the
right eye sits ``baseline_m`` along the left camera's +x axis, so
``disparity = x_left - x_right = f * B / Z > 0``.

Regions built to fool a stereo matcher (:class:`FoolKind`, marked in
``RenderedFrame.fooled`` / ``fooled_kind`` for the left view):

- ``TEXTURELESS``: one box face of uniform colour. Lighting is Lambertian with
  a constant normal per face, so the face is exactly constant in both eyes; a
  matcher has nothing to match inside it and must interpolate from its edges.
- ``REPETITIVE``: a low fence of periodic vertical stripes (variation only
  along the epipolar lines; period about 1.7x the fence's own disparity, well
  inside the search range), wider than the view so that its ends, the only
  unambiguous vertical edges, never show: several disparities match equally.
- ``SUBTITLE``: a burned-in caption (dark box at 80% opacity, bold text) drawn
  at the same image position in both eyes after rendering. Its disparity is 0,
  which contradicts the ground behind it; the ground truth there stays the
  geometry behind the caption (the label we want the filter to protect).

Texture coordinates are metric coordinates on each surface, so textures move
with correct parallax; textures are periodic tiles with box-filtered mip maps,
sampled trilinearly with a level chosen from the pixel footprint (distant or
grazing surfaces do not alias, and the two eyes see the same pattern). There
is no anti-aliasing of silhouettes (edges are single-sample, identical rule in
both eyes).

Demo clips (:func:`write_demo_clip`) also carry a simulated monocular
prediction (affine-invariant inverse depth, like Depth Anything V2 relative),
see :func:`mono_inverse_depth` for what it sees under the caption and why.
"""

from __future__ import annotations

import enum
import functools
import json
import math
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from .conventions import intrinsics_from_fov, sample_key, sanitize_name

__all__ = [
    "Box",
    "CameraPose",
    "DemoClip",
    "FoolKind",
    "Light",
    "PlanePatch",
    "RenderedFrame",
    "Scene",
    "SkyGradient",
    "StereoRig",
    "Subtitle",
    "Texture",
    "Trajectory",
    "apply_motion_blur",
    "default_scene",
    "label_accuracy",
    "mono_inverse_depth",
    "render_frame",
    "write_demo_clip",
    "write_image_pair_folder",
]

Vec3 = tuple[float, float, float]
RGB = tuple[float, float, float]  # 0..1, stored as round(255 * value)

# Rays hitting a surface closer than this (metres) are ignored.
_NEAR_M = 1e-3
# Texture tiles are square, this many texels per side (a power of two so the
# box-filtered mip chain halves exactly down to 1x1).
_TILE = 256
# cv2.remap refuses maps with a side >= 32767 (and stores coordinates in 16
# bits): scattered samples are wrapped into the tile and laid out in rows of
# this width.
_REMAP_ROW = 4096
# Relative amplitude of the smooth multiplicative noise of the simulated mono
# prediction: |mono - (s / Z + t)| <= MONO_NOISE_REL * s / Z.
MONO_NOISE_REL = 0.01
# Video containers tried in order: mp4v is in every opencv-python wheel's
# ffmpeg; MJPG in AVI is OpenCV's own writer, always present.
_VIDEO_CANDIDATES = (("clip.mp4", "mp4v"), ("clip.avi", "MJPG"))
# ffmpeg's default group-of-pictures length for mpeg4 (key frame interval).
_MP4V_GOP = 12
SOURCE_NAME = sanitize_name(Path("clip.mp4").stem)  # keys clip_000000, ...


class FoolKind(enum.IntEnum):
    """Codes of ``RenderedFrame.fooled_kind`` and of ``fooled/*.png``."""

    NONE = 0
    TEXTURELESS = 1
    REPETITIVE = 2
    SUBTITLE = 3


# --------------------------------------------------------------------------
# Scene description
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class StereoRig:
    """A rectified pinhole stereo pair: both eyes share ``K``, the right eye is
    ``baseline_m`` to the right of the left one."""

    width: int = 640
    height: int = 360
    fov_deg: float = 60.0  # horizontal field of view
    baseline_m: float = 0.15

    def __post_init__(self) -> None:
        if self.width < 8 or self.height < 8:
            raise ValueError(f"rig must be at least 8x8 px, got {self.width}x{self.height}")
        if self.baseline_m <= 0:
            raise ValueError(f"baseline_m must be > 0, got {self.baseline_m}")
        intrinsics_from_fov(self.width, self.height, self.fov_deg)  # validates fov

    @property
    def K(self) -> np.ndarray:
        """float64 (3, 3), the same ``K`` the pipeline derives from ``--fov-deg``."""
        return intrinsics_from_fov(self.width, self.height, self.fov_deg)

    @property
    def focal_px(self) -> float:
        return float(self.K[0, 0])

    def to_json(self) -> dict:
        return {
            "width": self.width,
            "height": self.height,
            "fov_deg": self.fov_deg,
            "baseline_m": self.baseline_m,
            "K": self.K.tolist(),
        }


@dataclass(frozen=True)
class Texture:
    """A procedural, periodic surface texture, deterministic from ``seed``.

    kind:
      ``"noise"``   multi-scale value noise (6 octaves, 64 to 2 texels) mixing ``color_a`` and
                    ``color_b``, with a little independent per-channel noise;
      ``"checker"`` squares of ``period_texels / 2`` texels alternating between
                    the two colours, modulated by value noise (``noise_amp``) so
                    that it is not perfectly periodic;
      ``"stripes"`` vertical bars (varying along the surface's u axis only) of
                    period ``period_texels`` — deliberately periodic;
      ``"uniform"`` ``color_a`` everywhere — deliberately textureless.

    ``texel_m`` is the size of one texel on the surface; a tile repeats every
    ``256 * texel_m`` metres. ``period_texels`` must divide 256.
    """

    kind: str = "noise"
    color_a: RGB = (0.5, 0.5, 0.5)
    color_b: RGB = (0.8, 0.8, 0.8)
    texel_m: float = 0.01
    period_texels: int = 32
    noise_amp: float = 0.3
    seed: int = 0

    def __post_init__(self) -> None:
        if self.kind not in ("noise", "checker", "stripes", "uniform"):
            raise ValueError(f"unknown texture kind {self.kind!r}")
        if self.texel_m <= 0:
            raise ValueError(f"texel_m must be > 0, got {self.texel_m}")
        if self.kind in ("checker", "stripes") and (
            self.period_texels < 2 or _TILE % self.period_texels
        ):
            raise ValueError(f"period_texels must divide {_TILE}, got {self.period_texels}")


@dataclass(frozen=True)
class PlanePatch:
    """A textured rectangle (or an infinite plane) in world coordinates.

    Points are ``center + a * axis_u + b * axis_v`` with ``|a| <= size[0]/2``,
    ``|b| <= size[1]/2`` (``math.inf`` for an unbounded direction). ``axis_u``
    and ``axis_v`` must be orthonormal; ``(a, b)`` are the texture coordinates
    in metres (texture columns follow ``axis_u``).
    """

    name: str
    center: Vec3
    axis_u: Vec3
    axis_v: Vec3
    size: tuple[float, float]
    texture: Texture
    fool: FoolKind = FoolKind.NONE

    def __post_init__(self) -> None:
        u, v = np.asarray(self.axis_u, float), np.asarray(self.axis_v, float)
        if abs(np.linalg.norm(u) - 1) > 1e-6 or abs(np.linalg.norm(v) - 1) > 1e-6 or abs(u @ v) > 1e-6:
            raise ValueError(f"{self.name}: axis_u and axis_v must be orthonormal")
        if not (self.size[0] > 0 and self.size[1] > 0):
            raise ValueError(f"{self.name}: size must be positive, got {self.size}")

    @property
    def normal(self) -> np.ndarray:
        """float64 (3,), ``axis_u x axis_v`` (orientation is resolved per view)."""
        return np.cross(self.axis_u, self.axis_v)

    @property
    def bounded(self) -> bool:
        return math.isfinite(self.size[0]) and math.isfinite(self.size[1])

    def corners(self) -> np.ndarray:
        """float64 (4, 3) world corners of a bounded patch."""
        c, u, v = (np.asarray(x, float) for x in (self.center, self.axis_u, self.axis_v))
        hu, hv = self.size[0] / 2, self.size[1] / 2
        return np.stack([c + su * hu * u + sv * hv * v for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1))])

    @staticmethod
    def oriented(
        name: str,
        center: Vec3,
        size: tuple[float, float],
        texture: Texture,
        *,
        yaw_deg: float = 0.0,
        tilt_deg: float = 0.0,
        fool: FoolKind = FoolKind.NONE,
    ) -> PlanePatch:
        """A board that starts upright facing the camera at rest (u = world +x,
        v = world +y, down), leans back by ``tilt_deg`` about its u axis, then
        turns by ``yaw_deg`` about the vertical."""
        rot = _rot_y(np.deg2rad(yaw_deg)) @ _rot_x(np.deg2rad(tilt_deg))
        u, v = rot @ np.array([1.0, 0, 0]), rot @ np.array([0, 1.0, 0])
        return PlanePatch(name, center, _vec(u), _vec(v), size, texture, fool)


@dataclass(frozen=True)
class Box:
    """A box of half extents ``half_size`` turned by ``yaw_deg`` about the
    vertical; each face is a :class:`PlanePatch`.

    Faces are named by their outward local axis: ``"+x"``, ``"-x"``, ``"+y"``
    (bottom, y is down), ``"-y"`` (top), ``"+z"``, ``"-z"`` (the face seen by a
    camera looking along +z when ``yaw_deg`` is 0). ``face_textures`` overrides
    the texture (and fool kind) of named faces.
    """

    name: str
    center: Vec3
    half_size: Vec3
    texture: Texture
    yaw_deg: float = 0.0
    face_textures: tuple[tuple[str, Texture, FoolKind], ...] = ()

    def faces(self) -> tuple[PlanePatch, ...]:
        rot = _rot_y(np.deg2rad(self.yaw_deg))
        c = np.asarray(self.center, float)
        overrides = {name: (tex, fool) for name, tex, fool in self.face_textures}
        unknown = set(overrides) - {"+x", "-x", "+y", "-y", "+z", "-z"}
        if unknown:
            raise ValueError(f"{self.name}: unknown face names {sorted(unknown)}")
        out = []
        for k in range(3):
            i, j = [a for a in range(3) if a != k]
            for sign, label in ((1.0, "+"), (-1.0, "-")):
                face = f"{label}{'xyz'[k]}"
                tex, fool = overrides.get(face, (self.texture, FoolKind.NONE))
                out.append(
                    PlanePatch(
                        name=f"{self.name}{face}",
                        center=_vec(c + sign * self.half_size[k] * rot[:, k]),
                        axis_u=_vec(rot[:, i]),
                        axis_v=_vec(rot[:, j]),
                        size=(2 * self.half_size[i], 2 * self.half_size[j]),
                        texture=tex,
                        fool=fool,
                    )
                )
        return tuple(out)


@dataclass(frozen=True)
class SkyGradient:
    """Sky colour as a function of the ray's elevation only: identical in both
    eyes for the same pixel (disparity 0), smooth, without texture."""

    horizon: RGB = (0.80, 0.86, 0.93)
    zenith: RGB = (0.33, 0.52, 0.82)
    # Elevation (sine of the angle above the horizon) at which the zenith
    # colour is reached.
    full_at: float = 0.6


@dataclass(frozen=True)
class Light:
    """Lambertian shading: ``albedo * (ambient + (1 - ambient) * max(0, n.l))``,
    with the normal oriented towards the left eye, so each face gets one
    constant factor shared by both eyes."""

    towards_light: Vec3 = (-0.45, -1.0, -0.6)  # world, up is -y
    ambient: float = 0.35


@dataclass(frozen=True)
class Subtitle:
    """A burned-in caption, drawn at the same pixels in both eyes.

    ``box`` is ``(x0, y0, x1, y1)`` as fractions of the image size; the box is
    blended with ``box_alpha`` and the text is drawn opaque on top.
    """

    text: str = "SUBTITLE: same pixels in both eyes"
    box: tuple[float, float, float, float] = (0.22, 0.80, 0.78, 0.93)
    box_rgb: RGB = (0.05, 0.05, 0.05)
    text_rgb: RGB = (1.0, 1.0, 0.9)
    box_alpha: float = 0.8

    def pixel_box(self, width: int, height: int) -> tuple[int, int, int, int]:
        """Integer ``(x0, y0, x1, y1)``, half-open."""
        x0, y0, x1, y1 = self.box
        return (
            int(round(x0 * width)),
            int(round(y0 * height)),
            max(int(round(x1 * width)), int(round(x0 * width)) + 1),
            max(int(round(y1 * height)), int(round(y0 * height)) + 1),
        )


@dataclass(frozen=True, eq=False)
class CameraPose:
    """rotation: float64 (3, 3), camera-to-world (columns are the left
    camera's x, y, z axes in the world); center: float64 (3,), left eye."""

    rotation: np.ndarray
    center: np.ndarray

    def to_json(self) -> dict:
        return {"rotation": self.rotation.tolist(), "center": self.center.tolist()}


@dataclass(frozen=True)
class Trajectory:
    """A smooth, bounded, deterministic rig motion (sums of sinusoids), valid
    for clips of any length.

    At time ``t`` (seconds), with ``w = 2 pi / period_s``: the left eye is at
    ``start + (sway sin(1.3wt+p), bob sin(2wt+p), dolly (1 - cos wt))`` and
    looks along world +z turned by yaw ``yaw_deg sin(0.9wt+p+0.5)``, pitched
    down by ``pitch_down_deg + pitch_amp_deg sin(1.7wt+p)`` and rolled by
    ``roll_deg sin(1.1wt+p+1)`` (``p = phase``).
    """

    start: Vec3 = (0.0, -1.5, 0.0)
    dolly_m: float = 1.2
    sway_m: float = 0.35
    bob_m: float = 0.03
    yaw_deg: float = 7.0
    pitch_down_deg: float = 6.0
    pitch_amp_deg: float = 1.5
    roll_deg: float = 1.0
    period_s: float = 8.0
    phase: float = 0.0

    @staticmethod
    def static(start: Vec3 = (0.0, -1.5, 0.0), pitch_down_deg: float = 0.0) -> Trajectory:
        """A camera that never moves (level when ``pitch_down_deg`` is 0)."""
        return Trajectory(
            start=start, dolly_m=0.0, sway_m=0.0, bob_m=0.0, yaw_deg=0.0,
            pitch_down_deg=pitch_down_deg, pitch_amp_deg=0.0, roll_deg=0.0,
        )

    def pose(self, t: float) -> CameraPose:
        w, p = 2 * np.pi / self.period_s, self.phase
        offset = np.array(
            [
                self.sway_m * np.sin(1.3 * w * t + p),
                self.bob_m * np.sin(2.0 * w * t + p),
                self.dolly_m * (1.0 - np.cos(w * t)),
            ]
        )
        yaw = np.deg2rad(self.yaw_deg * np.sin(0.9 * w * t + p + 0.5))
        pitch = np.deg2rad(self.pitch_down_deg + self.pitch_amp_deg * np.sin(1.7 * w * t + p))
        roll = np.deg2rad(self.roll_deg * np.sin(1.1 * w * t + p + 1.0))
        # y is down: a negative rotation about x tilts the optical axis towards +y.
        rotation = _rot_y(yaw) @ _rot_x(-pitch) @ _rot_z(roll)
        return CameraPose(rotation, np.asarray(self.start, float) + offset)


@dataclass(frozen=True)
class Scene:
    """Everything :func:`render_frame` needs; primitives are
    :class:`PlanePatch` or :class:`Box`."""

    rig: StereoRig
    primitives: tuple[PlanePatch | Box, ...]
    trajectory: Trajectory = Trajectory()
    sky: SkyGradient = SkyGradient()
    light: Light = Light()
    subtitle: Subtitle | None = None

    @functools.cached_property
    def patches(self) -> tuple[PlanePatch, ...]:
        """All planar surfaces (boxes expanded into faces); ``surface_id``
        values of a :class:`RenderedFrame` index this tuple."""
        out: list[PlanePatch] = []
        for prim in self.primitives:
            out.extend(prim.faces() if isinstance(prim, Box) else (prim,))
        return tuple(out)

    def surface_index(self, name: str) -> int:
        names = [p.name for p in self.patches]
        if name not in names:
            raise KeyError(f"no surface named {name!r}; have {names}")
        return names.index(name)


def default_scene(
    width: int = 640,
    height: int = 360,
    *,
    seed: int = 0,
    fov_deg: float = 60.0,
    baseline_m: float = 0.15,
    subtitle: bool = True,
    trajectory: Trajectory | None = None,
) -> Scene:
    """The demo scene: ground, back wall (sky above it), a tilted board, two
    boxes (one with a textureless face), a low striped fence and a caption.

    The layout is fixed so the fooling regions are always in view; ``seed``
    picks the texture patterns and colours and the trajectory's phase.
    Disparities span about 3-35 px at 640 px width (depths 2.4-30 m), plus 0 in
    the sky.
    """
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5E7]))
    seeds = iter(rng.integers(0, 2**31 - 1, size=16).tolist())

    def jitter(rgb: RGB, amount: float = 0.08) -> RGB:
        return _vec(np.clip(np.asarray(rgb) + rng.uniform(-amount, amount, 3), 0.02, 0.98))

    ground = PlanePatch(
        "ground",
        center=(0.0, 0.0, 0.0),
        axis_u=(1.0, 0.0, 0.0),
        axis_v=(0.0, 0.0, 1.0),
        size=(math.inf, math.inf),
        texture=Texture("checker", jitter((0.42, 0.36, 0.28)), jitter((0.62, 0.55, 0.42)),
                        texel_m=0.01, period_texels=64, noise_amp=0.7, seed=next(seeds)),
    )
    wall = PlanePatch.oriented(
        "back_wall", (0.0, -2.6, 28.0), (70.0, 5.2),
        Texture("noise", jitter((0.35, 0.15, 0.12)), jitter((0.95, 0.75, 0.55)), texel_m=0.04, seed=next(seeds)),
    )
    tilted = PlanePatch.oriented(
        "tilted_board", (-3.4, -1.0, 9.0), (3.0, 2.2),
        Texture("noise", jitter((0.10, 0.30, 0.15)), jitter((0.85, 0.95, 0.60)), texel_m=0.008, seed=next(seeds)),
        yaw_deg=40.0, tilt_deg=20.0,
    )
    # Wider than the view: its ends, the only unambiguous vertical edges, stay
    # outside the image, and its top/bottom edges are horizontal (no cue).
    stripes = PlanePatch.oriented(
        "striped_fence", (0.0, -0.4, 15.0), (80.0, 0.8),
        Texture("stripes", (0.12, 0.12, 0.15), (0.92, 0.92, 0.88), texel_m=0.008, period_texels=32),
        fool=FoolKind.REPETITIVE,
    )
    box_a = Box(
        "box_a", (1.7, -0.6, 7.5), (0.6, 0.6, 0.6),
        Texture("noise", jitter((0.25, 0.30, 0.55)), jitter((0.75, 0.80, 0.95)), texel_m=0.008, seed=next(seeds)),
        yaw_deg=18.0,
        face_textures=(("-z", Texture("uniform", (0.78, 0.74, 0.62)), FoolKind.TEXTURELESS),),
    )
    box_b = Box(
        "box_b", (-1.3, -0.45, 5.2), (0.45, 0.45, 0.45),
        Texture("checker", jitter((0.55, 0.20, 0.20)), jitter((0.95, 0.75, 0.45)),
                texel_m=0.006, period_texels=32, noise_amp=0.6, seed=next(seeds)),
        yaw_deg=-32.0,
    )
    if trajectory is None:
        trajectory = Trajectory(phase=float(rng.uniform(0.0, 2 * np.pi)))
    return Scene(
        rig=StereoRig(width, height, fov_deg, baseline_m),
        primitives=(ground, wall, tilted, stripes, box_a, box_b),
        trajectory=trajectory,
        subtitle=Subtitle() if subtitle else None,
    )


# --------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------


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
    return _sample_atlas(_texture_atlas(tex), s_u * inv_texel, s_v * inv_texel, lod)


def _sample_atlas(atlas: _MipAtlas, u: np.ndarray, v: np.ndarray, lod: np.ndarray) -> np.ndarray:
    """Trilinear lookup in a periodic mip chain. u, v: (N,) float32 texel
    coordinates of level 0 (texel j covers [j, j + 1)); lod: (N,) level;
    returns (N, 3) float32."""
    n_levels = atlas.scales.size
    lod = np.minimum(np.maximum(lod, np.float32(0)), np.float32(n_levels - 1))
    level = np.minimum(lod.astype(np.intp), n_levels - 2)
    frac = (lod - level)[:, None]
    # Wrap once into the level-0 tile [0, 256]; every level is a power-of-two
    # shrink of it (x - floor(x / s) * s: np.mod is several times slower).
    inv_tile = np.float32(1.0 / _TILE)
    u0 = u - np.floor(u * inv_tile) * np.float32(_TILE)
    v0 = v - np.floor(v * inv_tile) * np.float32(_TILE)
    lo = _bilinear_atlas(atlas, u0, v0, level)
    hi = _bilinear_atlas(atlas, u0, v0, level + 1)
    lo += (hi - lo) * frac
    return lo


def _bilinear_atlas(atlas: _MipAtlas, u0: np.ndarray, v0: np.ndarray, level: np.ndarray) -> np.ndarray:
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


# --------------------------------------------------------------------------
# Textures
# --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _MipAtlas:
    """All mip levels of one periodic tile side by side in one float32 image
    (258, sum(size + 2), 3). Level L (size s = 256 / 2^L) occupies rows
    1..s and columns offset+1..offset+s, framed by a wrapped copy of its last
    row/column before and its first row/column after, so bilinear reads of
    any coordinate in [0, s] stay inside the level and wrap correctly."""

    image: np.ndarray
    col0: np.ndarray  # float32 (levels,): offset + 0.5, see _bilinear_atlas
    scales: np.ndarray  # float32 (levels,): 2^-L


@functools.lru_cache(maxsize=32)
def _texture_atlas(tex: Texture) -> _MipAtlas:
    """Periodic (256, 256, 3) tile of ``tex`` and its box-filtered mip chain
    down to 1x1 (each level the exact 2x2 mean of the previous, so it stays
    periodic), packed as a :class:`_MipAtlas`."""
    rng = np.random.default_rng(np.random.SeedSequence([tex.seed, 0x7E1]))
    a, b = np.asarray(tex.color_a, np.float32), np.asarray(tex.color_b, np.float32)
    if tex.kind == "uniform":
        tile = np.broadcast_to(a, (_TILE, _TILE, 3)).copy()
    elif tex.kind == "stripes":
        phase = 2 * np.pi * (np.arange(_TILE) + 0.5) / tex.period_texels
        # A soft square wave: strong edges every half period, nothing along v.
        s = 0.5 + 0.5 * np.clip(2.5 * np.sin(phase), -1, 1)
        row = a + (b - a) * s[:, None].astype(np.float32)
        tile = np.broadcast_to(row[None], (_TILE, _TILE, 3)).copy()
    else:
        m = _fractal_noise(rng, octaves=(4, 8, 16, 32, 64, 128))
        if tex.kind == "checker":
            j = np.arange(_TILE) // (tex.period_texels // 2)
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
    image = np.zeros((_TILE + 2, sum(m.shape[0] + 2 for m in mips), 3), np.float32)
    offsets = []
    col = 0
    for m in mips:
        size = m.shape[0]
        offsets.append(col)
        image[: size + 2, col : col + size + 2] = np.pad(m, ((1, 1), (1, 1), (0, 0)), mode="wrap")
        col += size + 2
    image.setflags(write=False)
    sizes = np.array([m.shape[0] for m in mips], np.float32)
    return _MipAtlas(
        image=image,
        col0=np.array(offsets, np.float32) + np.float32(0.5),
        scales=(sizes / _TILE).astype(np.float32),
    )


def _fractal_noise(rng: np.random.Generator, octaves: Iterable[int]) -> np.ndarray:
    """Sum of periodic value-noise octaves (lattice of ``c x c`` cells per
    tile, amplitude x0.8 per octave), stretched to [0, 1]; (256, 256)."""
    total = np.zeros((_TILE, _TILE), np.float64)
    for amp_exp, cells in enumerate(octaves):
        g = rng.random((cells, cells))
        pos = (np.arange(_TILE) + 0.5) * cells / _TILE
        i0 = np.floor(pos).astype(np.intp)
        fr = pos - i0
        fr = fr * fr * (3 - 2 * fr)  # smoothstep: C1 continuous at lattice points
        i0 %= cells
        i1 = (i0 + 1) % cells
        along_x = g[:, i0] * (1 - fr) + g[:, i1] * fr  # (cells, TILE)
        total += 0.8**amp_exp * (along_x[i0] * (1 - fr)[:, None] + along_x[i1] * fr[:, None])
    return ((total - total.min()) / max(np.ptp(total), 1e-12)).astype(np.float32)


# --------------------------------------------------------------------------
# Simulated monocular prediction
# --------------------------------------------------------------------------


def mono_inverse_depth(
    depth: np.ndarray, scale: float, shift: float, *, noise_seed: int, noise_rel: float = MONO_NOISE_REL
) -> np.ndarray:
    """A simulated affine-invariant inverse-depth prediction (like Depth
    Anything V2 relative) of the left view: float32 (H, W),

        ``scale * (1 / Z) * (1 + noise_rel * n(x, y)) + shift``,

    where ``n`` is a smooth field in [-1, 1] (three low-frequency plane waves,
    well under two cycles per image, from ``noise_seed``). In the sky
    ``1 / Z = 0``, so the value there is exactly ``shift`` (the far end of the
    range, as relative models output).

    It is built from the true depth, so it does not see the caption: a burned-in
    subtitle carries no monocular depth cue of its own and mono models mostly
    paint it onto the surface behind it, like a poster. This is the case the
    normal filter exists for — teacher and mono disagree at the caption — and
    the one that makes the demo a test of the filter rather than of the mono
    model. The textureless and striped surfaces are also shaped correctly (mono
    needs no correspondences), while the stereo teacher fails there.

    depth: float32 (H, W), ``inf`` in the sky.
    """
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    h, w = depth.shape
    rng = np.random.default_rng(np.random.SeedSequence([noise_seed, 0x3D0]))
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    field_ = np.zeros((h, w))
    waves = 3
    for _ in range(waves):
        fx, fy = rng.uniform(-1.5, 1.5, 2)
        field_ += np.sin(2 * np.pi * (fx * xx / w + fy * yy / h) + rng.uniform(0, 2 * np.pi))
    field_ /= waves  # |n| <= 1
    inv = 1.0 / depth.astype(np.float64)  # 0 in the sky
    return (scale * inv * (1.0 + noise_rel * field_) + shift).astype(np.float32)


# --------------------------------------------------------------------------
# Writers
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class DemoClip:
    """What :func:`write_demo_clip` wrote.

    ``video`` is the side-by-side clip (left eye in the left half); the maps
    are named ``<key>.npy`` / ``<key>.png`` with ``key = clip_<frame:06d>``, the
    sample key the curation engine builds from the video's stem.
    """

    out_dir: Path
    video: Path
    codec: str  # fourcc actually used, "mp4v" or "MJPG"
    gt_dir: Path  # float32 (H, W) left disparity, 0 in sky
    mono_dir: Path  # float32 (H, W) affine-invariant inverse depth
    fooled_dir: Path  # uint8 (H, W) FoolKind codes, PNG
    scene_json: Path
    rig: StereoRig
    fps: float
    num_frames: int
    source_name: str
    duplicate_frames: tuple[int, ...]
    blurred_frames: tuple[int, ...]
    frame_times_s: tuple[float, ...] = field(repr=False)

    @property
    def K(self) -> np.ndarray:
        return self.rig.K

    def key(self, frame_index: int) -> str:
        return sample_key(self.source_name, frame_index)


def write_demo_clip(
    out_dir: str | Path,
    *,
    width: int = 640,
    height: int = 360,
    num_frames: int = 60,
    fps: float = 30,
    seed: int = 0,
    duplicate_frames: Sequence[int] | None = None,
    blurred_frames: Sequence[int] | None = None,
    blur_kernel_px: int | None = None,
    scene: Scene | None = None,
) -> DemoClip:
    """Render a side-by-side demo clip with ground truth and simulated mono.

    Writes under ``out_dir``: ``clip.mp4`` (``mp4v``; ``clip.avi`` with MJPG if
    this OpenCV cannot write and read back an mp4), ``gt/clip_XXXXXX.npy``,
    ``mono/clip_XXXXXX.npy``, ``fooled/clip_XXXXXX.png`` for every frame, and
    ``scene.json`` (rig with ``K``, ``baseline_m``, ``fov_deg``; per frame the
    time, pose, mono scale/shift and whether it is a duplicate or blurred).

    duplicate_frames: frame ``i`` listed here repeats frame ``i - 1`` exactly
        (the camera pauses: same pose, same rendered bytes; in the video the
        decoded copies differ only by codec noise); default: 3 frames from
        about 40% of the clip, off the encoder's key frames (none if the clip
        is shorter than 8 frames).
    blurred_frames: frames whose images get a horizontal box blur of
        ``blur_kernel_px`` (default ``max(9, width // 32)``); default: one frame
        at 70% of the clip.
    scene: defaults to :func:`default_scene` ``(width, height, seed=seed)``.
    """
    out = Path(out_dir)
    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    if fps <= 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    if duplicate_frames is None:
        # Keep the copies off mp4v's key frames (every 12th frame): a key frame
        # re-encodes the picture, and its decoded copy would differ visibly.
        start = int(0.4 * num_frames)
        while any(i % _MP4V_GOP == 0 for i in range(start, start + 3)):
            start += 1
        duplicate_frames = tuple(range(start, start + 3)) if start + 3 <= num_frames and num_frames >= 8 else ()
    if blurred_frames is None:
        blurred_frames = (int(0.7 * num_frames),) if num_frames >= 4 else ()
    dups = tuple(sorted(set(int(i) for i in duplicate_frames)))
    blurs = tuple(sorted(set(int(i) for i in blurred_frames)))
    if any(not 0 < i < num_frames for i in dups):
        raise ValueError(f"duplicate_frames must be in [1, {num_frames}), got {dups}")
    if any(not 0 <= i < num_frames for i in blurs):
        raise ValueError(f"blurred_frames must be in [0, {num_frames}), got {blurs}")
    if scene is None:
        scene = default_scene(width, height, seed=seed)
    rig = scene.rig
    kernel = blur_kernel_px if blur_kernel_px is not None else max(9, rig.width // 32)

    gt_dir, mono_dir, fooled_dir = out / "gt", out / "mono", out / "fooled"
    for d in (gt_dir, mono_dir, fooled_dir):
        d.mkdir(parents=True, exist_ok=True)

    # A duplicate frame does not advance the clock of the trajectory.
    dup_set = set(dups)
    pose_index, p = [], -1
    for i in range(num_frames):
        p += 0 if i in dup_set else 1
        pose_index.append(p)
    times = tuple(pi / float(fps) for pi in pose_index)

    def mono_params(i: int) -> tuple[float, float, int]:
        # Depend on the pose, not the frame index: a model fed the same image
        # twice answers the same.
        prng = np.random.default_rng(np.random.SeedSequence([seed, pose_index[i], 0x40]))
        return float(prng.uniform(2.0, 8.0)), float(prng.uniform(0.05, 0.5)), int(prng.integers(0, 2**31 - 1))

    def render(i: int) -> RenderedFrame:
        frame = render_frame(scene, times[i])
        return apply_motion_blur(frame, kernel) if i in blurs else frame

    def side_by_side(frame: RenderedFrame) -> np.ndarray:
        return np.concatenate([frame.left, frame.right], axis=1)

    sink = _VideoSink(out, (2 * rig.width, rig.height), fps)
    frames_meta = []
    for i in range(num_frames):
        frame = render(i)
        mono_scale, mono_shift, noise_seed = mono_params(i)
        key = sample_key(SOURCE_NAME, i)
        np.save(gt_dir / f"{key}.npy", frame.disparity_gt)
        np.save(mono_dir / f"{key}.npy", mono_inverse_depth(frame.depth_gt, mono_scale, mono_shift, noise_seed=noise_seed))
        cv2.imwrite(str(fooled_dir / f"{key}.png"), frame.fooled_kind)
        sink.write(side_by_side(frame))
        frames_meta.append(
            {
                "frame_index": i,
                "key": key,
                "time_s": times[i],
                "duplicate_of": i - 1 if i in dup_set else None,
                "blur_px": frame.blur_px,
                "mono_scale": mono_scale,
                "mono_shift": mono_shift,
                "pose": frame.pose.to_json(),
                "fooled_fraction": {k.name.lower(): float(np.mean(frame.fooled_kind == k)) for k in FoolKind if k},
                "sky_fraction": float(frame.sky_gt.mean()),
            }
        )
    video, codec = sink.finish(lambda i: side_by_side(render(i)))

    meta = {
        "source_name": SOURCE_NAME,
        "video": video.name,
        "codec": codec,
        "fps": fps,
        "num_frames": num_frames,
        "layout": "side-by-side, left eye in the left half",
        "rig": rig.to_json(),
        "seed": seed,
        "duplicate_frames": list(dups),
        "blurred_frames": list(blurs),
        "blur_kernel_px": kernel,
        "gt": {"dir": "gt", "what": "left disparity f*B/Z in px, float32 .npy, 0 in sky"},
        "mono": {
            "dir": "mono",
            "kind": "inverse",
            "what": "mono_scale / Z * (1 + noise_rel * n) + mono_shift; equals mono_shift in sky; "
            "built from true depth (does not see the subtitle)",
            "noise_rel": MONO_NOISE_REL,
        },
        "fooled": {"dir": "fooled", "codes": {k.name.lower(): int(k) for k in FoolKind}},
        "surfaces": [p.name for p in scene.patches],
        "frames": frames_meta,
    }
    scene_json = out / "scene.json"
    scene_json.write_text(json.dumps(meta, indent=1))
    return DemoClip(
        out_dir=out,
        video=video,
        codec=codec,
        gt_dir=gt_dir,
        mono_dir=mono_dir,
        fooled_dir=fooled_dir,
        scene_json=scene_json,
        rig=rig,
        fps=float(fps),
        num_frames=num_frames,
        source_name=SOURCE_NAME,
        duplicate_frames=dups,
        blurred_frames=blurs,
        frame_times_s=times,
    )


class _VideoSink:
    """Streams side-by-side frames (uint8 (H, 2W, 3) RGB) into the first
    ``(file name, fourcc)`` candidate that opens, so a clip never sits in
    memory; :meth:`finish` checks the file reads back with the right frame
    count and size and otherwise re-encodes, from ``rerender``, with the next
    candidates (warning that it fell back)."""

    def __init__(self, out: Path, size_wh: tuple[int, int], fps: float,
                 candidates: Sequence[tuple[str, str]] = _VIDEO_CANDIDATES):
        self.out, self.size, self.fps = out, size_wh, float(fps)
        self.candidates = list(candidates)
        self.count = 0
        self._next = 0
        self._open_next()

    def _open_next(self) -> None:
        while self._next < len(self.candidates):
            name, fourcc = self.candidates[self._next]
            self._next += 1
            self.path, self.fourcc = self.out / name, fourcc
            self.writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*fourcc), self.fps, self.size)
            if self.writer.isOpened():
                return
            self.writer.release()
            self.path.unlink(missing_ok=True)
        tried = ", ".join(f"{name} ({fourcc})" for name, fourcc in self.candidates)
        raise RuntimeError(f"this OpenCV build could write none of: {tried}")

    def write(self, frame_rgb: np.ndarray) -> None:
        self.writer.write(cv2.cvtColor(frame_rgb, cv2.COLOR_RGB2BGR))
        self.count += 1

    def finish(self, rerender) -> tuple[Path, str]:
        """rerender(i) -> frame i again (only called after a failed check)."""
        expected = (self.count, self.size[1], self.size[0])
        while True:
            self.writer.release()
            if _video_shape(self.path) == expected:
                break
            self.path.unlink(missing_ok=True)
            self._open_next()
            for i in range(expected[0]):
                self.writer.write(cv2.cvtColor(rerender(i), cv2.COLOR_RGB2BGR))
        if (self.path.name, self.fourcc) != tuple(self.candidates[0]):
            name0, fourcc0 = self.candidates[0]
            warnings.warn(
                f"could not write {name0} ({fourcc0}) with this OpenCV; wrote {self.path.name} ({self.fourcc}) instead",
                RuntimeWarning,
                stacklevel=3,
            )
        return self.path, self.fourcc


def _video_shape(path: Path) -> tuple[int, int, int]:
    """(frames decoded, height, width) of a video; (0, 0, 0) if unreadable."""
    cap = cv2.VideoCapture(str(path))
    count, shape = 0, (0, 0)
    try:
        while True:
            ok, img = cap.read()
            if not ok:
                break
            if count == 0:
                shape = img.shape[:2]
            elif img.shape[:2] != shape:
                return 0, 0, 0
            count += 1
    finally:
        cap.release()
    return count, *shape


def write_image_pair_folder(
    out_dir: str | Path,
    *,
    num_pairs: int,
    width: int,
    height: int,
    seed: int,
    scene: Scene | None = None,
) -> Path:
    """Write ``num_pairs`` rectified pairs as lossless PNGs: ``left/pair_000.png``,
    ``right/pair_000.png`` (same names), ``gt/pair_000.npy`` (float32 left
    disparity, 0 in sky, named by the left file stem) and ``scene.json`` (rig,
    per-pair time and pose). Pairs are 0.7 s apart on the trajectory.
    Returns ``out_dir``.
    """
    if num_pairs < 1:
        raise ValueError(f"num_pairs must be >= 1, got {num_pairs}")
    out = Path(out_dir)
    dirs = {name: out / name for name in ("left", "right", "gt")}
    for d in dirs.values():
        d.mkdir(parents=True, exist_ok=True)
    if scene is None:
        scene = default_scene(width, height, seed=seed)
    digits = max(3, len(str(num_pairs - 1)))
    pairs = []
    for k in range(num_pairs):
        stem = f"pair_{k:0{digits}d}"
        frame = render_frame(scene, 0.7 * k)
        for eye, img in (("left", frame.left), ("right", frame.right)):
            if not cv2.imwrite(str(dirs[eye] / f"{stem}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
                raise OSError(f"could not write {dirs[eye] / f'{stem}.png'}")
        np.save(dirs["gt"] / f"{stem}.npy", frame.disparity_gt)
        pairs.append({"stem": stem, "time_s": frame.time_s, "pose": frame.pose.to_json()})
    meta = {"rig": scene.rig.to_json(), "seed": seed, "gt": "left disparity px, 0 in sky", "pairs": pairs}
    (out / "scene.json").write_text(json.dumps(meta, indent=1))
    return out


# --------------------------------------------------------------------------
# Evaluation
# --------------------------------------------------------------------------


def label_accuracy(pred_disp: np.ndarray, gt_disp: np.ndarray, label_mask: np.ndarray) -> dict[str, float]:
    """Accuracy of a disparity label against ground truth, per pixel.

    pred_disp, gt_disp: float (H, W) disparity in px; NaN or non-finite pred is
    "no label". label_mask: bool (H, W), the pixels the label claims.

    Evaluated pixels: ``label_mask & (gt > 0) & finite(pred)`` (``gt == 0`` is
    sky or unknown). Returns

    - ``epe_px``: mean |pred - gt| over evaluated pixels (px, per pixel);
    - ``bad1_pct`` / ``bad3_pct``: % of evaluated pixels with error > 1 / > 3 px;
    - ``num_pixels``: evaluated pixels;
    - ``num_unlabelled``: pixels in ``label_mask & (gt > 0)`` whose pred is not
      finite (excluded above);
    - ``coverage_pct``: evaluated pixels as % of all ``gt > 0`` pixels.

    Metrics are NaN when no pixel is evaluated.
    """
    pred = np.asarray(pred_disp, dtype=np.float64)
    gt = np.asarray(gt_disp, dtype=np.float64)
    mask = np.asarray(label_mask)
    if pred.shape != gt.shape or mask.shape != gt.shape or gt.ndim != 2:
        raise ValueError(f"shapes must match (H, W): pred {pred.shape}, gt {gt.shape}, mask {mask.shape}")
    if mask.dtype != np.bool_:
        raise ValueError(f"label_mask must be bool, got {mask.dtype}")
    with np.errstate(invalid="ignore"):
        has_gt = np.isfinite(gt) & (gt > 0)
    claimed = mask & has_gt
    ok = claimed & np.isfinite(pred)
    n = int(ok.sum())
    n_gt = int(has_gt.sum())
    if n == 0:
        epe = bad1 = bad3 = float("nan")
    else:
        err = np.abs(pred[ok] - gt[ok])
        epe = float(err.mean())
        bad1 = float(100.0 * np.mean(err > 1.0))
        bad3 = float(100.0 * np.mean(err > 3.0))
    return {
        "epe_px": epe,
        "bad1_pct": bad1,
        "bad3_pct": bad3,
        "num_pixels": n,
        "num_unlabelled": int(claimed.sum()) - n,
        "coverage_pct": float(100.0 * n / n_gt) if n_gt else float("nan"),
    }


# --------------------------------------------------------------------------
# Small helpers
# --------------------------------------------------------------------------


def _vec(a: Iterable[float]) -> Vec3:
    x, y, z = (float(v) for v in a)
    return (x, y, z)


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], float)


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], float)


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], float)
