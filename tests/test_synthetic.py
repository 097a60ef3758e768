"""The synthetic stereo generator: ground truth checked against geometry, its images and the engine.

Geometry: plane equations, f*B/Z, an independent ray cast; images: warping
right to left; files: what the engine expects."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from stereo_data_engine.conventions import intrinsics_from_fov, sample_key, sanitize_name
from stereo_data_engine.synthetic import (
    MONO_NOISE_REL,
    FoolKind,
    Scene,
    Trajectory,
    apply_motion_blur,
    default_scene,
    label_accuracy,
    render_frame,
    write_demo_clip,
    write_image_pair_folder,
)
from stereo_data_engine.synthetic.video import VideoSink

CAMERA_HEIGHT_M = 1.5  # default trajectory start: y = -1.5, ground y = 0


@pytest.fixture(scope="module")
def scene() -> Scene:
    return default_scene(320, 180, seed=3)


@pytest.fixture(scope="module")
def frame(scene):
    return render_frame(scene, 0.9)


def _rays(k: np.ndarray, h: int, w: int) -> np.ndarray:
    """float64 (H, W, 3) camera rays (x, y, 1) of every pixel."""
    xx, yy = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    return np.stack([(xx - k[0, 2]) / k[0, 0], (yy - k[1, 2]) / k[1, 1], np.ones_like(xx)], axis=-1)


# ----------------------------------------------------------------- geometry


def test_depth_is_the_nearest_plane_hit_of_an_independent_ray_cast(scene, frame):
    """Brute force in float64, every surface over the whole image (no image
    windows, no float32): nearest hit depth and surface must agree."""
    h, w = frame.depth_gt.shape
    rot, c = frame.pose.rotation, frame.pose.center
    rays_w = _rays(frame.K, h, w) @ rot.T  # world directions, camera z = 1
    best = np.full((h, w), np.inf)
    best_id = np.full((h, w), -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        for i, p in enumerate(scene.patches):
            n = p.normal
            t = (n @ (np.asarray(p.center) - c)) / (rays_w @ n)
            hit = t > 1e-3
            pts = c + t[..., None] * rays_w - np.asarray(p.center)
            for axis, extent in ((p.axis_u, p.size[0]), (p.axis_v, p.size[1])):
                if np.isfinite(extent):
                    hit &= np.abs(pts @ np.asarray(axis)) <= extent / 2
            closer = hit & (t < best)
            best[closer] = t[closer]
            best_id[closer] = i
    same_depth = np.isclose(frame.depth_gt, best, rtol=1e-4) | (np.isinf(frame.depth_gt) & np.isinf(best))
    # Only single-sample silhouettes may flip under float32 rounding.
    assert same_depth.mean() > 0.998
    agree = best_id == frame.surface_id
    assert agree.mean() > 0.995
    both = agree & np.isfinite(best)
    np.testing.assert_allclose(frame.depth_gt[both], best[both], rtol=1e-5)


def test_disparity_is_f_times_baseline_over_depth(frame):
    fb = frame.K[0, 0] * frame.baseline_m
    finite = np.isfinite(frame.depth_gt)
    assert frame.disparity_gt.dtype == np.float32 and frame.depth_gt.dtype == np.float32
    # One float32 rounding of the float64 quotient of the stored depth.
    np.testing.assert_allclose(frame.disparity_gt[finite], fb / frame.depth_gt[finite].astype(np.float64), rtol=1.2e-7)
    assert np.all(frame.disparity_gt[finite] > 0)


def test_level_camera_ground_has_the_analytic_disparity():
    """A level camera at height h over the plane y = 0: row v hits the ground
    at Z = h f / (v - cy), so disparity = B (v - cy) / h, whatever f is."""
    sc = default_scene(200, 120, trajectory=Trajectory.static((0.0, -CAMERA_HEIGHT_M, 0.0)), subtitle=False)
    fr = render_frame(sc, 0.0)
    ground = fr.surface_id == sc.surface_index("ground")
    assert ground.mean() > 0.2
    cy, f = fr.K[1, 2], fr.K[0, 0]
    v = np.broadcast_to(np.arange(fr.depth_gt.shape[0], dtype=np.float64)[:, None], ground.shape)
    np.testing.assert_allclose(fr.disparity_gt[ground], fr.baseline_m * (v[ground] - cy) / CAMERA_HEIGHT_M, rtol=1e-5)
    np.testing.assert_allclose(fr.depth_gt[ground], CAMERA_HEIGHT_M * f / (v[ground] - cy), rtol=1e-5)
    # Nothing above the horizon row can be ground.
    assert not ground[: int(np.floor(cy)) + 1].any()


def test_ground_normals_are_the_plane_normal_in_the_camera_frame(scene, frame):
    ground = frame.surface_id == scene.surface_index("ground")
    up_cam = frame.pose.rotation.T @ np.array([0.0, -1.0, 0.0])  # camera is above the ground
    np.testing.assert_allclose(frame.normals_gt[ground], np.broadcast_to(up_cam, (ground.sum(), 3)), atol=1e-6)


def test_normals_are_unit_and_face_the_camera(frame):
    h, w = frame.depth_gt.shape
    hit = ~frame.sky_gt
    n = frame.normals_gt[hit].astype(np.float64)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-6)
    assert np.all(np.einsum("ij,ij->i", n, _rays(frame.K, h, w)[hit]) < 0)


def test_sky_has_zero_disparity_infinite_depth_and_no_normal(frame):
    sky = frame.sky_gt
    assert sky.dtype == np.bool_ and 0.05 < sky.mean() < 0.5
    np.testing.assert_array_equal(sky, frame.surface_id < 0)
    assert np.all(frame.disparity_gt[sky] == 0) and np.all(np.isinf(frame.depth_gt[sky]))
    assert np.all(np.isnan(frame.normals_gt[sky]))
    assert np.all(np.isfinite(frame.depth_gt[~sky])) and np.all(np.isfinite(frame.normals_gt[~sky]))
    # The ground is infinite: a ray that misses everything must point above the horizon.
    h, w = sky.shape
    up = -(_rays(frame.K, h, w)[sky] @ frame.pose.rotation.T)[:, 1]
    assert np.all(up > 0)


# ------------------------------------------------------ images vs geometry


def _warp_right_to_left(fr, disparity: np.ndarray) -> np.ndarray:
    h, w = disparity.shape
    xx, yy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    return cv2.remap(fr.right.astype(np.float32), xx - disparity, yy, cv2.INTER_LINEAR)


def test_right_image_warped_by_gt_disparity_reproduces_the_left(scene, frame):
    d = frame.disparity_gt
    h, w = d.shape
    rows = np.arange(h)[:, None]
    x0 = np.floor(np.arange(w)[None, :] - d).astype(int)
    inside = (x0 >= 0) & (x0 + 1 < w)
    x0c, x1c = np.clip(x0, 0, w - 1), np.clip(x0 + 1, 0, w - 1)
    # Non-occluded: both right pixels used by the interpolation see the same surface.
    visible = inside & (frame.surface_id_right[rows, x0c] == frame.surface_id) & (frame.surface_id_right[rows, x1c] == frame.surface_id)
    # The caption is pasted on both images, so it also hides what the right eye sees.
    bx0, by0, bx1, by1 = scene.subtitle.pixel_box(w, h)
    caption_right = (rows >= by0) & (rows < by1) & (x1c >= bx0) & (x0c < bx1)
    textured = np.array([p.texture.kind != "uniform" for p in scene.patches] + [False])[frame.surface_id]
    m = visible & textured & ~frame.fooled & ~caption_right
    assert m.mean() > 0.4

    err = np.abs(_warp_right_to_left(frame, d) - frame.left).mean(axis=-1)
    err_off = np.abs(_warp_right_to_left(frame, d + 1.0) - frame.left).mean(axis=-1)
    # Residual: uint8 rounding plus bilinear resampling of band-limited textures.
    assert err[m].mean() < 1.2
    assert np.median(err[m]) < 0.8
    # One pixel off must be clearly worse: the images carry the disparity.
    assert err_off[m].mean() > 3 * err[m].mean()


def test_fooling_regions_are_present_and_behave_as_documented(scene, frame):
    for kind in (FoolKind.TEXTURELESS, FoolKind.REPETITIVE, FoolKind.SUBTITLE):
        assert (frame.fooled_kind == kind).mean() > 0.01, kind
    np.testing.assert_array_equal(frame.fooled, frame.fooled_kind != FoolKind.NONE)

    # Textureless: one exact colour (constant albedo and Lambert factor).
    flat = frame.fooled_kind == FoolKind.TEXTURELESS
    assert len(np.unique(frame.left[flat].reshape(-1, 3), axis=0)) == 1

    # Repetitive: along each image row the fence repeats; its colour varies
    # along x only (vertical stripes), so neighbouring rows agree.
    fence = frame.surface_id == scene.surface_index("striped_fence")
    both = fence[1:] & fence[:-1]
    assert np.abs(frame.left[1:].astype(int) - frame.left[:-1])[both].mean() < 3

    # Subtitle: fully covered text pixels are identical in both eyes, and the
    # ground truth is the geometry behind the caption.
    h, w = frame.disparity_gt.shape
    x0, y0, x1, y1 = scene.subtitle.pixel_box(w, h)
    box = np.zeros((h, w), bool)
    box[y0:y1, x0:x1] = True
    np.testing.assert_array_equal(frame.fooled_kind == FoolKind.SUBTITLE, box)
    text_rgb = np.round(np.asarray(scene.subtitle.text_rgb) * 255).astype(np.uint8)
    text = box & np.all(frame.left == text_rgb, axis=-1)
    assert text.sum() > 20
    np.testing.assert_array_equal(frame.left[text], frame.right[text])

    bare = render_frame(Scene(scene.rig, scene.primitives, scene.trajectory), frame.time_s)
    np.testing.assert_array_equal(bare.disparity_gt, frame.disparity_gt)
    np.testing.assert_array_equal(bare.left[~box], frame.left[~box])
    assert bare.disparity_gt[box].min() > 1.0  # the caption covers near ground, far from disparity 0


def test_render_is_deterministic_and_seed_changes_textures():
    a = render_frame(default_scene(96, 64, seed=1), 0.4)
    b = render_frame(default_scene(96, 64, seed=1), 0.4)
    c = render_frame(default_scene(96, 64, seed=2), 0.4)
    for name in ("left", "right", "disparity_gt", "depth_gt", "normals_gt", "fooled_kind"):
        assert getattr(a, name).tobytes() == getattr(b, name).tobytes(), name
    assert a.left.tobytes() != c.left.tobytes()


def test_motion_blur_blurs_images_only(frame):
    blurred = apply_motion_blur(frame, 9)
    lap = lambda img: cv2.Laplacian(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), cv2.CV_64F).var()  # noqa: E731
    assert lap(blurred.left) < 0.5 * lap(frame.left) and lap(blurred.right) < 0.5 * lap(frame.right)
    assert blurred.disparity_gt is frame.disparity_gt and blurred.blur_px == 9


# ------------------------------------------------------------ demo clip


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    out = tmp_path_factory.mktemp("clip")
    return write_demo_clip(out, width=128, height=72, num_frames=10, fps=10, seed=5,
                           duplicate_frames=(4, 5), blurred_frames=(7,))


def _read_video(path: Path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        frames.append(img)
    cap.release()
    return frames


def test_video_reads_back_with_frame_count_and_size(clip):
    frames = _read_video(clip.video)
    assert len(frames) == clip.num_frames == 10
    assert all(f.shape == (72, 2 * 128, 3) for f in frames)
    assert clip.codec in ("mp4v", "MJPG")
    assert clip.video.suffix == (".mp4" if clip.codec == "mp4v" else ".avi")


def test_video_falls_back_to_mjpg_avi_and_says_so(tmp_path):
    """A codec this build cannot write (no such fourcc) makes the sink move on
    to MJPG in AVI, with a warning; the file reads back frame for frame."""
    frames = [np.full((48, 128, 3), 40 * i, np.uint8) for i in range(5)]
    sink = VideoSink(tmp_path, (128, 48), 10, candidates=(("clip.mp4", "XXXX"), ("clip.avi", "MJPG")))
    for f in frames:
        sink.write(f)
    with pytest.warns(RuntimeWarning, match="clip.avi"):
        path, codec = sink.finish(lambda i: frames[i])
    assert (path.name, codec) == ("clip.avi", "MJPG") and not (tmp_path / "clip.mp4").exists()
    decoded = _read_video(path)
    assert len(decoded) == 5 and decoded[0].shape == (48, 128, 3)
    # Same order, same grey levels up to JPEG/YUV rounding.
    np.testing.assert_allclose([d.mean() for d in decoded], [40 * i for i in range(5)], atol=2)


def test_files_are_named_by_the_engine_sample_keys(clip):
    source = sanitize_name(clip.video.stem)
    assert source == clip.source_name == "clip"
    for i in range(clip.num_frames):
        key = sample_key(source, i)
        assert clip.key(i) == key
        gt = np.load(clip.gt_dir / f"{key}.npy")
        mono = np.load(clip.mono_dir / f"{key}.npy")
        assert gt.shape == mono.shape == (72, 128) and gt.dtype == mono.dtype == np.float32
        assert (clip.fooled_dir / f"{key}.png").is_file()
    assert len(list(clip.gt_dir.iterdir())) == clip.num_frames


def test_scene_json_carries_the_rig(clip):
    meta = json.loads(clip.scene_json.read_text())
    rig = meta["rig"]
    np.testing.assert_allclose(rig["K"], intrinsics_from_fov(128, 72, rig["fov_deg"]))
    np.testing.assert_allclose(rig["K"], clip.K)
    assert rig["baseline_m"] == clip.rig.baseline_m > 0
    assert meta["duplicate_frames"] == [4, 5] and meta["blurred_frames"] == [7]
    assert [f["key"] for f in meta["frames"]] == [clip.key(i) for i in range(10)]


def test_duplicate_frames_are_exact_copies(clip):
    def raw(folder, i):
        return (folder / f"{clip.key(i)}.npy").read_bytes()

    for folder in (clip.gt_dir, clip.mono_dir):
        assert raw(folder, 3) == raw(folder, 4) == raw(folder, 5)
        assert raw(folder, 2) != raw(folder, 3) and raw(folder, 5) != raw(folder, 6)
    # The rendered images of a paused camera are byte-identical too.
    scene = default_scene(128, 72, seed=5)
    a, b = render_frame(scene, clip.frame_times_s[3]), render_frame(scene, clip.frame_times_s[5])
    assert a.left.tobytes() == b.left.tobytes() and a.right.tobytes() == b.right.tobytes()
    # In the video only codec noise separates them, far below real motion.
    v = [f.astype(np.int16) for f in _read_video(clip.video)]
    moving = np.mean([np.abs(v[i] - v[i - 1]).mean() for i in (1, 2, 3, 7, 8, 9)])
    assert np.abs(v[4] - v[3]).mean() < 0.25 * moving
    assert np.abs(v[5] - v[4]).mean() < 0.25 * moving


def test_blurred_frame_is_blurred_in_the_video(clip):
    v = _read_video(clip.video)
    sharp = [cv2.Laplacian(cv2.cvtColor(f, cv2.COLOR_BGR2GRAY), cv2.CV_64F).var() for f in v]
    assert sharp[7] < 0.5 * min(sharp[6], sharp[8])


def test_mono_is_affine_in_gt_inverse_depth_up_to_the_documented_noise(clip):
    meta = json.loads(clip.scene_json.read_text())
    fb = clip.K[0, 0] * clip.rig.baseline_m
    for f in meta["frames"]:
        gt = np.load(clip.gt_dir / f"{f['key']}.npy").astype(np.float64)
        mono = np.load(clip.mono_dir / f"{f['key']}.npy").astype(np.float64)
        s, t = f["mono_scale"], f["mono_shift"]
        inv_depth = gt / fb  # 1/Z; 0 in the sky
        exact = s * inv_depth + t
        # Noise bound plus float32 storage of mono and of gt.
        bound = MONO_NOISE_REL * s * inv_depth + 1e-6 * np.abs(exact)
        assert np.all(np.abs(mono - exact) <= bound)
        # The same formula holds under the caption (mono sees the true shape)...
        # ...and in the sky, where 1/Z = 0 leaves exactly the shift.
        np.testing.assert_array_equal(mono[gt == 0], np.float32(t))
        # A free least-squares fit recovers the affine map.
        hit = gt > 0
        a = np.stack([inv_depth[hit], np.ones(hit.sum())], axis=1)
        (s_fit, t_fit), *_ = np.linalg.lstsq(a, mono[hit], rcond=None)
        assert abs(s_fit / s - 1) < 2 * MONO_NOISE_REL and abs(t_fit - t) < 2 * MONO_NOISE_REL * s * inv_depth.max()


def test_same_seed_same_bytes(tmp_path):
    kw = dict(width=96, height=64, num_frames=3, duplicate_frames=(), blurred_frames=())
    a = write_demo_clip(tmp_path / "a", seed=11, **kw)
    b = write_demo_clip(tmp_path / "b", seed=11, **kw)
    c = write_demo_clip(tmp_path / "c", seed=12, **kw)
    for sub in ("gt", "mono", "fooled"):
        names = sorted(p.name for p in (a.out_dir / sub).iterdir())
        assert names == sorted(p.name for p in (b.out_dir / sub).iterdir())
        for n in names:
            assert (a.out_dir / sub / n).read_bytes() == (b.out_dir / sub / n).read_bytes(), (sub, n)
    assert a.scene_json.read_bytes() == b.scene_json.read_bytes()
    assert (a.mono_dir / "clip_000000.npy").read_bytes() != (c.mono_dir / "clip_000000.npy").read_bytes()


def test_bad_frame_lists_are_refused(tmp_path):
    with pytest.raises(ValueError, match="duplicate_frames"):
        write_demo_clip(tmp_path, width=64, height=48, num_frames=4, duplicate_frames=(0,))
    with pytest.raises(ValueError, match="blurred_frames"):
        write_demo_clip(tmp_path, width=64, height=48, num_frames=4, blurred_frames=(4,))


# ------------------------------------------------------ image-pair folder


def test_image_pair_folder_matches_the_renders(tmp_path):
    root = write_image_pair_folder(tmp_path / "pairs", num_pairs=3, width=96, height=64, seed=4)
    lefts = sorted(p.name for p in (root / "left").iterdir())
    assert lefts == ["pair_000.png", "pair_001.png", "pair_002.png"]
    assert lefts == sorted(p.name for p in (root / "right").iterdir())
    scene = default_scene(96, 64, seed=4)
    meta = json.loads((root / "scene.json").read_text())
    for name, pair in zip(lefts, meta["pairs"]):
        stem = Path(name).stem
        fr = render_frame(scene, pair["time_s"])
        left = cv2.cvtColor(cv2.imread(str(root / "left" / name)), cv2.COLOR_BGR2RGB)
        right = cv2.cvtColor(cv2.imread(str(root / "right" / name)), cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(left, fr.left)  # PNG is lossless
        np.testing.assert_array_equal(right, fr.right)
        np.testing.assert_array_equal(np.load(root / "gt" / f"{stem}.npy"), fr.disparity_gt)
    np.testing.assert_allclose(meta["rig"]["K"], intrinsics_from_fov(96, 64, meta["rig"]["fov_deg"]))


# ------------------------------------------------------------ label_accuracy


def test_label_accuracy_on_hand_made_arrays():
    nan = np.nan
    gt = np.array([[10, 10, 10, 0], [20, 20, nan, 5]], np.float32)
    pred = np.array([[10.5, 12, 6, 3], [20, nan, 20, 5.2]], np.float32)
    mask = np.array([[1, 1, 1, 1], [1, 1, 1, 0]], bool)
    r = label_accuracy(pred, gt, mask)
    # gt > 0: 6 pixels; the mask drops (1, 3); (1, 1) has no prediction.
    # Errors of the 4 evaluated pixels: 0.5, 2, 4, 0.
    assert r["num_pixels"] == 4 and r["num_unlabelled"] == 1
    assert r["epe_px"] == pytest.approx((0.5 + 2 + 4 + 0) / 4)
    assert r["bad1_pct"] == pytest.approx(100 * 2 / 4)
    assert r["bad3_pct"] == pytest.approx(100 * 1 / 4)
    assert r["coverage_pct"] == pytest.approx(100 * 4 / 6)


def test_label_accuracy_edge_cases():
    gt = np.full((2, 3), 8.0, np.float32)
    perfect = label_accuracy(gt.copy(), gt, np.ones_like(gt, bool))
    assert perfect["epe_px"] == 0 and perfect["bad1_pct"] == 0 and perfect["coverage_pct"] == 100
    # Exactly 1 px off is not "> 1 px".
    assert label_accuracy(gt + 1, gt, np.ones_like(gt, bool))["bad1_pct"] == 0
    empty = label_accuracy(gt, gt, np.zeros_like(gt, bool))
    assert empty["num_pixels"] == 0 and np.isnan(empty["epe_px"]) and np.isnan(empty["bad3_pct"])
    with pytest.raises(ValueError, match="shapes"):
        label_accuracy(gt, gt[:1], np.ones_like(gt, bool))
    with pytest.raises(ValueError, match="bool"):
        label_accuracy(gt, gt, np.ones_like(gt))
