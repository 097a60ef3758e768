"""Files on disk: a side-by-side demo clip with ground truth and mono, or a folder of image pairs.

:func:`write_demo_clip` writes the video, per-frame ground truth, the simulated
mono prediction (see :func:`.mono.mono_inverse_depth` for what it sees under
the caption and why), fooled-region codes and ``scene.json``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..conventions import sample_key, sanitize_name
from .mono import MONO_NOISE_REL, mono_inverse_depth
from .render import RenderedFrame, apply_motion_blur, render_frame
from .scene import FoolKind, Scene, StereoRig, default_scene
from .video import VideoSink

# ffmpeg's default group-of-pictures length for mpeg4 (key frame interval).
_MP4V_GOP = 12
SOURCE_NAME = sanitize_name(Path("clip.mp4").stem)  # keys clip_000000, ...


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

    sink = VideoSink(out, (2 * rig.width, rig.height), fps)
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
