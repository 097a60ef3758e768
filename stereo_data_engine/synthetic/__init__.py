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

Modules, in the order a clip is made: :mod:`.scene` (what is in the world),
:mod:`.textures` (surface patterns and their mip chains), :mod:`.render` (ray
casting with ground truth), :mod:`.mono` (simulated mono prediction),
:mod:`.video` (container fallback), :mod:`.clips` (files on disk),
:mod:`.scoring` (label accuracy against ground truth). Every public name of
these is re-exported here. Scenes for one purpose live in their own modules
and are imported from there: :mod:`.street` (a real-looking street that a
correct teacher should pass, for calibrating the normal check).
"""

from .clips import SOURCE_NAME, DemoClip, write_demo_clip, write_image_pair_folder
from .mono import MONO_NOISE_REL, mono_inverse_depth
from .render import RenderedFrame, apply_motion_blur, render_frame
from .scene import (
    Box,
    CameraPose,
    FoolKind,
    Light,
    PlanePatch,
    Scene,
    SkyGradient,
    StereoRig,
    Subtitle,
    Texture,
    Trajectory,
    default_scene,
)
from .scoring import label_accuracy

__all__ = [
    "Box",
    "CameraPose",
    "DemoClip",
    "FoolKind",
    "Light",
    "MONO_NOISE_REL",
    "PlanePatch",
    "RenderedFrame",
    "SOURCE_NAME",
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
