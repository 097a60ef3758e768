"""Scene description: rig, surfaces, sky, light, caption, trajectory and the demo layout.

A :class:`Scene` is a rectified pinhole stereo rig (:class:`StereoRig`) moving
along a smooth :class:`Trajectory` through textured planar surfaces
(:class:`PlanePatch`, :class:`Box`) under a :class:`SkyGradient`. World frame:
metres, x right, **y down**, z forward; the ground is ``y = 0``.
"""

from __future__ import annotations

import enum
import functools
import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from ..conventions import intrinsics_from_fov

Vec3 = tuple[float, float, float]
RGB = tuple[float, float, float]  # 0..1, stored as round(255 * value)

# Texture tiles are square, this many texels per side (a power of two so the
# box-filtered mip chain halves exactly down to 1x1).
TILE_TEXELS = 256


class FoolKind(enum.IntEnum):
    """Codes of ``RenderedFrame.fooled_kind`` and of ``fooled/*.png``."""

    NONE = 0
    TEXTURELESS = 1
    REPETITIVE = 2
    SUBTITLE = 3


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
            self.period_texels < 2 or TILE_TEXELS % self.period_texels
        ):
            raise ValueError(f"period_texels must divide {TILE_TEXELS}, got {self.period_texels}")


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
