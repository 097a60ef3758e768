"""A real-looking street scene for calibrating the normal check.

Unlike :func:`~stereo_data_engine.synthetic.scene.default_scene` nothing here
is built to fool a matcher (no caption, no stripes, no textureless face): the
scene is what a correct teacher should pass. It is made of what ordinary
footage shows and the demo lacks:

- a ground that recedes to the horizon (slanted in the image, disparity
  falling from ~40 px at the bottom to a few px), with fine asphalt-like noise;
- two long flat building walls along the street, seen at grazing angles
  (strongly slanted planes), with low-contrast plaster-like texture;
- a far facade closing the street (small disparities, where normals from
  disparity are most sensitive to noise) and a parked box;
- sky above.

Textures are the renderer's multi-scale value noise, which has a natural,
roughly 1/f spectrum; colours are muted. Rendering, ground truth and the
simulated mono are those of the package (:func:`render_frame`,
:func:`mono_inverse_depth`).
"""

from __future__ import annotations

from .scene import Box, PlanePatch, Scene, StereoRig, Texture, Trajectory

__all__ = ["street_scene"]


def street_scene(width: int = 640, height: int = 360, *, seed: int = 0, fov_deg: float = 60.0,
                 baseline_m: float = 0.12) -> Scene:
    """The street: ground, two side walls, a far facade, a box; see the module
    docstring. ``seed`` picks the texture patterns; the camera walks down the
    street (the default :class:`Trajectory`, pitched a little down)."""
    seeds = iter(range(1000 * seed + 1, 1000 * seed + 20))
    inf = float("inf")
    ground = PlanePatch(
        "ground", center=(0.0, 0.0, 0.0), axis_u=(1.0, 0.0, 0.0), axis_v=(0.0, 0.0, 1.0), size=(inf, inf),
        texture=Texture("noise", (0.30, 0.30, 0.31), (0.52, 0.50, 0.48), texel_m=0.006, seed=next(seeds)),
    )
    # Walls along the street (turned 90 degrees: parallel to the viewing direction).
    left_wall = PlanePatch.oriented(
        "left_wall", (-3.2, -3.0, 16.0), (40.0, 6.0),
        Texture("noise", (0.62, 0.55, 0.47), (0.80, 0.74, 0.64), texel_m=0.012, seed=next(seeds)), yaw_deg=90.0,
    )
    right_wall = PlanePatch.oriented(
        "right_wall", (3.4, -2.5, 16.0), (40.0, 5.0),
        Texture("noise", (0.50, 0.52, 0.56), (0.70, 0.72, 0.76), texel_m=0.012, seed=next(seeds)), yaw_deg=-90.0,
    )
    facade = PlanePatch.oriented(
        "facade", (0.0, -4.0, 36.0), (7.0, 8.0),
        Texture("noise", (0.45, 0.32, 0.26), (0.78, 0.62, 0.50), texel_m=0.03, seed=next(seeds)),
    )
    box = Box(
        "parked_box", (1.6, -0.7, 8.0), (0.8, 0.7, 1.6),
        Texture("noise", (0.20, 0.24, 0.32), (0.60, 0.64, 0.72), texel_m=0.008, seed=next(seeds)), yaw_deg=8.0,
    )
    return Scene(
        rig=StereoRig(width, height, fov_deg, baseline_m),
        primitives=(ground, left_wall, right_wall, facade, box),
        trajectory=Trajectory(sway_m=0.2, yaw_deg=4.0, phase=0.3 * seed),
        subtitle=None,
    )
