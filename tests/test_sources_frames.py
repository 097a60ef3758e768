from __future__ import annotations


import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from conftest import textured_pair, write_sbs_video
from stereo_data_engine.frames import (
    eye_size_for_layout,
    FrameReadError,
    SourceReadError,
    frame_change,
    iter_frames,
    probe_source,
    sharpness_score,
    split_packed,
    thumbnail,
)
from stereo_data_engine.sources import SourceError, resolve_sources


def _pairs(n=6, h=64, w=96, d=6):
    out = []
    for i in range(n):
        left, right = textured_pair(h, w + 4 * n, d, seed=3)
        out.append((np.ascontiguousarray(left[:, 4 * i : 4 * i + w]), np.ascontiguousarray(right[:, 4 * i : 4 * i + w])))
    return out


@pytest.mark.parametrize("layout", ["sbs", "tb", "sbs-half", "tb-half"])
def test_layouts_split_into_full_size_eyes(tmp_path, layout):
    pairs = _pairs()
    path = write_sbs_video(tmp_path / f"clip-{layout}.avi", pairs, layout=layout)
    (spec,) = resolve_sources([str(path)], layout=layout)
    info = probe_source(spec)
    assert info.num_frames == len(pairs)
    frames = list(iter_frames(spec, range(0, 6, 2), expected_end=6))
    assert [f.frame_index for f in frames] == [0, 2, 4]
    for f in frames:
        assert f.left.shape == (64, 96, 3) and f.right.shape == (64, 96, 3)
        ref_left, ref_right = pairs[f.frame_index]
        # MJPG (and half-resolution packing) is lossy: compare loosely, but the
        # eyes must not be swapped: each is much closer to its own reference.
        own = np.abs(f.left.astype(float) - ref_left).mean()
        other = np.abs(f.left.astype(float) - ref_right).mean()
        assert own < other


def test_swap_eyes(tmp_path):
    pairs = _pairs(3)
    path = write_sbs_video(tmp_path / "c.avi", pairs)
    (spec,) = resolve_sources([str(path)], swap_eyes=True)
    f = next(iter_frames(spec, range(0, 1), expected_end=3))
    assert np.abs(f.right.astype(float) - pairs[0][0]).mean() < np.abs(f.right.astype(float) - pairs[0][1]).mean()


def test_split_packed_is_exact_for_full_layouts():
    img = np.arange(4 * 6 * 3, dtype=np.uint8).reshape(4, 6, 3)
    left, right = split_packed(img, "sbs")
    assert np.array_equal(left, img[:, :3]) and np.array_equal(right, img[:, 3:])
    top, bottom = split_packed(img, "tb")
    assert np.array_equal(top, img[:2]) and np.array_equal(bottom, img[2:])


def test_odd_packed_sizes_are_source_errors():
    # OpenCV's writers round odd sizes, so check the rule itself.
    with pytest.raises(SourceReadError, match="odd side-by-side width 97"):
        eye_size_for_layout(97, 64, "sbs", "odd.mp4")
    with pytest.raises(SourceReadError, match="odd top-bottom height 65"):
        eye_size_for_layout(96, 65, "tb", "odd.mp4")
    assert eye_size_for_layout(97, 64, "tb") == (97, 32)


def test_missing_and_non_video_files(tmp_path):
    (spec,) = resolve_sources([str(tmp_path / "nope.mp4")])
    with pytest.raises(SourceReadError, match="no such file"):
        probe_source(spec)
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"this is not a video" * 100)
    (spec,) = resolve_sources([str(junk)])
    with pytest.raises(SourceReadError, match="cannot open as video"):
        probe_source(spec)


def test_eye_pair_files_and_size_mismatch(tmp_path):
    pairs = _pairs(4)
    lpath = write_sbs_video(tmp_path / "l.avi", [(l, l) for l, _ in pairs], layout="tb")
    # Two separate eye files: write each eye alone.
    for name, idx in (("left.avi", 0), ("right.avi", 1)):
        w = cv2.VideoWriter(str(tmp_path / name), cv2.VideoWriter_fourcc(*"MJPG"), 10, (96, 64))
        for p in pairs:
            w.write(cv2.cvtColor(p[idx], cv2.COLOR_RGB2BGR))
        w.release()
    (spec,) = resolve_sources([str(tmp_path / "left.avi")], right=str(tmp_path / "right.avi"))
    assert spec.kind == "video-pair"
    frames = list(iter_frames(spec, range(0, 4), expected_end=4))
    assert len(frames) == 4
    assert np.abs(frames[1].right.astype(float) - pairs[1][1]).mean() < np.abs(frames[1].right.astype(float) - pairs[1][0]).mean()
    (bad,) = resolve_sources([str(tmp_path / "left.avi")], right=str(lpath))
    with pytest.raises(SourceReadError, match="right eye file"):
        probe_source(bad)


def test_image_pair_folder(tmp_path):
    folder = tmp_path / "pairs"
    (folder / "left").mkdir(parents=True)
    (folder / "right").mkdir()
    pairs = _pairs(3)
    for i, (l, r) in enumerate(pairs):
        cv2.imwrite(str(folder / "left" / f"b{i}.png"), cv2.cvtColor(l, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(folder / "right" / f"b{i}.png"), cv2.cvtColor(r, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(folder / "left" / "c-odd.png"), np.zeros((10, 12, 3), np.uint8))
    cv2.imwrite(str(folder / "right" / "c-odd.png"), np.zeros((10, 14, 3), np.uint8))
    cv2.imwrite(str(folder / "left" / "d-lonely.png"), np.zeros((10, 12, 3), np.uint8))
    (spec,) = resolve_sources([str(folder)])
    assert spec.kind == "image-folder" and spec.name == "pairs"
    items = list(iter_frames(spec, range(0, probe_source(spec).num_frames), expected_end=None))
    assert [type(i).__name__ for i in items] == ["StereoFrame"] * 3 + ["FrameReadError"] * 2
    assert items[0].stem == "b0" and np.array_equal(items[0].left, pairs[0][0])  # PNG is lossless
    assert items[3].reason.startswith("size_mismatch") and "c-odd.png" in items[3].reason
    assert items[4].reason.startswith("missing_pair")


def test_truncated_video_reports_error(moving_plane_video):
    (spec,) = resolve_sources([str(moving_plane_video)])
    items = list(iter_frames(spec, range(0, 20, 2), expected_end=20))
    assert isinstance(items[-1], FrameReadError) and items[-1].reason.startswith("truncated")
    assert [i.frame_index for i in items[:-1]] == list(range(0, 12, 2))


def test_segment_read_equals_continuous_read(moving_plane_video):
    (spec,) = resolve_sources([str(moving_plane_video)])
    whole = list(iter_frames(spec, range(0, 12, 3), expected_end=12))
    tail = list(iter_frames(spec, range(6, 12, 3), expected_end=12))
    assert [f.frame_index for f in tail] == [6, 9]
    for a, b in zip(whole[2:], tail):
        assert np.array_equal(a.left, b.left) and np.array_equal(a.right, b.right)


def test_manifest_csv_txt_parquet(tmp_path, moving_plane_video):
    (tmp_path / "sub").mkdir()
    (tmp_path / "m.txt").write_text(f"# comment\n{moving_plane_video.name}\n\n")
    (tmp_path / "m.csv").write_text(f"source,layout,swap_eyes,name\n{moving_plane_video.name},tb,yes,My Clip\n")
    pq.write_table(pa.table({"source": [str(moving_plane_video)], "fov_deg": [70.0]}), tmp_path / "m.parquet")
    specs = list(resolve_sources([str(tmp_path / "m.txt"), str(tmp_path / "m.csv"), str(tmp_path / "m.parquet")]))
    assert [s.path for s in specs] == [str(moving_plane_video)] * 3
    assert specs[1].layout == "tb" and specs[1].swap_eyes and specs[1].name == "My-Clip"
    assert specs[2].fov_deg == 70.0
    # Same file three times: names stay unique.
    assert len({s.name for s in specs}) == 3


def test_manifest_errors(tmp_path):
    (tmp_path / "a.csv").write_text("path\nx.mp4\n")
    with pytest.raises(SourceError, match="no 'source' column"):
        list(resolve_sources([str(tmp_path / "a.csv")]))
    (tmp_path / "b.csv").write_text("source,colour\nx.mp4,red\n")
    with pytest.raises(SourceError, match="unknown manifest column"):
        list(resolve_sources([str(tmp_path / "b.csv")]))
    (tmp_path / "c.csv").write_text("source,layout\nx.mp4,diagonal\n")
    with pytest.raises(SourceError, match="c.csv:2: unknown layout 'diagonal'"):
        list(resolve_sources([str(tmp_path / "c.csv")]))
    with pytest.raises(SourceError, match="--right needs exactly one"):
        list(resolve_sources(["a.mp4", "b.mp4"], right="r.mp4"))


def test_hostile_source_names_are_sanitised(tmp_path):
    (spec,) = resolve_sources([str(tmp_path / "../../etc/x.y/..;rm -rf $HOME.mp4")])
    assert set(spec.name) <= set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789-")


def test_gates_measure_blur_and_change():
    left, _ = textured_pair(120, 200, 4)
    blurred = cv2.blur(left, (9, 9))
    assert sharpness_score(blurred) < sharpness_score(left) / 5
    t0 = thumbnail(left)
    assert frame_change(None, t0) is None
    assert frame_change(t0, thumbnail(left)) == 0.0
    assert frame_change(t0, thumbnail(np.roll(left, 10, axis=1))) > 5.0
