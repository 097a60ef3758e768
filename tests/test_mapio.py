"""Per-pixel map I/O: exact formats, round trips, and the error messages."""

from __future__ import annotations

import pickle
import struct

import cv2
import numpy as np
import pytest

from stereo_data_engine.mapio import (
    MapFormatError,
    find_map,
    read_kitti_disparity,
    read_map,
    read_mask,
    read_npy,
    read_pfm,
    read_png16,
    write_kitti_disparity,
    write_pfm,
    write_png16,
)


def _hand_pfm(path, rows_top_to_bottom, *, little: bool, magic=b"Pf", scale=1.0, sep=b"\n"):
    """Write a PFM byte by byte with struct, independent of write_pfm."""
    rows = np.asarray(rows_top_to_bottom, dtype=np.float64)
    h, w = rows.shape[:2]
    fmt = "<f" if little else ">f"
    body = b"".join(struct.pack(fmt, float(v)) for row in rows[::-1] for v in np.ravel(row))
    sign = -abs(scale) if little else abs(scale)
    path.write_bytes(magic + sep + b"%d %d" % (w, h) + sep + repr(sign).encode() + b"\n" + body)
    return path


# --------------------------------------------------------------------- PFM


@pytest.mark.parametrize("little", [True, False])
def test_hand_written_pfm_is_read_top_to_bottom(tmp_path, little):
    rows = [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]  # row 0 is the top row
    p = _hand_pfm(tmp_path / "a.pfm", rows, little=little, scale=3.5)
    m = read_pfm(p)
    assert m.dtype == np.float32 and m.shape == (2, 3)
    np.testing.assert_array_equal(m, np.float32(rows))


def test_hand_written_pfm_with_spaces_in_header(tmp_path):
    p = _hand_pfm(tmp_path / "a.pfm", [[7.0, 8.0]], little=True, sep=b" ")
    np.testing.assert_array_equal(read_pfm(p), [[7.0, 8.0]])


def test_hand_written_color_pfm(tmp_path):
    rgb = np.arange(2 * 2 * 3, dtype=np.float64).reshape(2, 2, 3)
    p = _hand_pfm(tmp_path / "c.pfm", rgb, little=False, magic=b"PF")
    np.testing.assert_array_equal(read_pfm(p), rgb.astype(np.float32))


@pytest.mark.parametrize("little", [True, False])
@pytest.mark.parametrize("shape", [(5, 7), (4, 3, 3)])
def test_pfm_round_trip(tmp_path, little, shape):
    a = np.random.default_rng(0).normal(size=shape).astype(np.float32)
    write_pfm(tmp_path / "r.pfm", a, little_endian=little)
    b = read_pfm(tmp_path / "r.pfm")
    np.testing.assert_array_equal(a, b)
    head = (tmp_path / "r.pfm").read_bytes()[:16]
    assert head.startswith(b"Pf\n" if len(shape) == 2 else b"PF\n")
    assert (b"-1.0" in head) == little


def test_write_pfm_bytes_are_bottom_row_first(tmp_path):
    write_pfm(tmp_path / "o.pfm", np.array([[1.0], [2.0]], np.float32), little_endian=True)
    raw = (tmp_path / "o.pfm").read_bytes()
    assert raw == b"Pf\n1 2\n-1.0\n" + struct.pack("<ff", 2.0, 1.0)


def test_read_map_pfm_inf_and_nan_become_nan(tmp_path):
    p = _hand_pfm(tmp_path / "i.pfm", [[1.5, np.inf], [-np.inf, np.nan]], little=True)
    m = read_map(p)
    assert m.dtype == np.float32
    assert m[0, 0] == 1.5
    assert np.isnan(m[0, 1]) and np.isnan(m[1, 0]) and np.isnan(m[1, 1])


def test_truncated_pfm(tmp_path):
    p = _hand_pfm(tmp_path / "t.pfm", np.ones((4, 4)), little=True)
    p.write_bytes(p.read_bytes()[:-5])
    with pytest.raises(MapFormatError, match=r"t\.pfm: truncated PFM.*needs 64 bytes, found 59"):
        read_map(p)


def test_pfm_header_without_samples_and_bad_magic(tmp_path):
    (tmp_path / "h.pfm").write_bytes(b"Pf\n2 2\n-1.0")
    with pytest.raises(MapFormatError, match=r"h\.pfm: truncated"):
        read_pfm(tmp_path / "h.pfm")
    (tmp_path / "m.pfm").write_bytes(b"P6\n2 2\n255\n" + bytes(12))
    with pytest.raises(MapFormatError, match=r"m\.pfm: not a PFM file"):
        read_pfm(tmp_path / "m.pfm")
    (tmp_path / "z.pfm").write_bytes(b"Pf\n1 1\n0.0\n" + bytes(4))
    with pytest.raises(MapFormatError, match="scale must be a non-zero"):
        read_pfm(tmp_path / "z.pfm")


def test_pfm_with_trailing_bytes_is_refused(tmp_path):
    p = _hand_pfm(tmp_path / "x.pfm", np.ones((2, 2)), little=True)
    p.write_bytes(p.read_bytes() + bytes(8))
    with pytest.raises(MapFormatError, match="8 unexpected trailing bytes"):
        read_pfm(p)


def test_read_map_rejects_color_pfm(tmp_path):
    write_pfm(tmp_path / "c.pfm", np.zeros((3, 4, 3), np.float32))
    with pytest.raises(MapFormatError, match=r"c\.pfm: expected a single-channel \(H, W\) map, got shape \(3, 4, 3\)"):
        read_map(tmp_path / "c.pfm")


# --------------------------------------------------------------------- PNG


def test_kitti_png_round_trip_and_zero_is_unknown(tmp_path):
    d = np.array([[0.0, 1.0, 255.99], [np.nan, 12.25, 0.001]], np.float32)
    write_kitti_disparity(tmp_path / "k.png", d)
    code = cv2.imread(str(tmp_path / "k.png"), cv2.IMREAD_UNCHANGED)
    assert code.dtype == np.uint16
    np.testing.assert_array_equal(code, [[0, 256, 65533], [0, 3136, 0]])
    back = read_kitti_disparity(tmp_path / "k.png")
    np.testing.assert_allclose(back[0, 1:], [1.0, 65533 / 256], rtol=0, atol=0)
    assert back[1, 1] == 12.25
    assert np.isnan(back[0, 0]) and np.isnan(back[1, 0]) and np.isnan(back[1, 2])


def test_generic_png16_scale_and_read_map_dispatch(tmp_path):
    depth = np.array([[0.5, 10.0], [60.0, 2.125]], np.float32)
    write_png16(tmp_path / "d.png", depth, scale=1000.0)
    np.testing.assert_allclose(read_png16(tmp_path / "d.png", 1000.0), depth, atol=0.5e-3)
    np.testing.assert_allclose(read_map(tmp_path / "d.png", png_scale=1000.0), depth, atol=0.5e-3)
    # The same file read with the KITTI scale gives a 1000/256 different value.
    np.testing.assert_allclose(read_map(tmp_path / "d.png"), depth * 1000.0 / 256.0, rtol=1e-6)


def test_write_png16_refuses_out_of_range(tmp_path):
    with pytest.raises(ValueError, match=r"values must lie in \[0, 255.996"):
        write_png16(tmp_path / "o.png", np.array([[300.0]]), scale=256.0)
    with pytest.raises(ValueError, match="values must lie"):
        write_png16(tmp_path / "o.png", np.array([[-1.0]]), scale=256.0)
    assert not (tmp_path / "o.png").exists()


def test_8bit_png_where_16bit_expected(tmp_path):
    cv2.imwrite(str(tmp_path / "viz.png"), np.full((4, 5), 7, np.uint8))
    with pytest.raises(MapFormatError, match=r"viz\.png: expected a 16-bit PNG map, got a 8-bit PNG"):
        read_map(tmp_path / "viz.png")


def test_multichannel_16bit_png(tmp_path):
    cv2.imwrite(str(tmp_path / "c.png"), np.ones((4, 5, 3), np.uint16))
    with pytest.raises(MapFormatError, match=r"c\.png: expected a single-channel 16-bit PNG, got 3 channels"):
        read_map(tmp_path / "c.png")


def test_corrupt_png(tmp_path):
    cv2.imwrite(str(tmp_path / "k.png"), np.ones((40, 50), np.uint16))
    raw = (tmp_path / "k.png").read_bytes()
    (tmp_path / "k.png").write_bytes(raw[:30])
    with pytest.raises(MapFormatError, match=r"k\.png: not a decodable PNG"):
        read_map(tmp_path / "k.png")


# --------------------------------------------------------------------- NPY


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.uint16, np.int32])
def test_npy_round_trip(tmp_path, dtype):
    a = (np.arange(12).reshape(3, 4) + 1).astype(dtype)
    np.save(tmp_path / "a.npy", a)
    m = read_map(tmp_path / "a.npy")
    assert m.dtype == np.float32 and m.shape == (3, 4) and m.flags.c_contiguous and m.flags.writeable
    np.testing.assert_array_equal(m, a.astype(np.float32))


def test_npy_nonfinite_to_nan_and_singleton_channel(tmp_path):
    a = np.array([[[1.0], [np.inf]], [[-np.inf], [2.0]]], np.float32)  # (2, 2, 1)
    np.save(tmp_path / "a.npy", a)
    m = read_map(tmp_path / "a.npy")
    assert m.shape == (2, 2)
    np.testing.assert_array_equal(np.isnan(m), [[False, True], [True, False]])
    np.save(tmp_path / "b.npy", a[:, :, 0][None])  # (1, 2, 2)
    assert read_map(tmp_path / "b.npy").shape == (2, 2)


def test_npy_wrong_dims(tmp_path):
    np.save(tmp_path / "v.npy", np.zeros((3, 4, 2), np.float32))
    with pytest.raises(MapFormatError, match=r"v\.npy: expected a single-channel \(H, W\) map, got shape \(3, 4, 2\)"):
        read_map(tmp_path / "v.npy")
    np.save(tmp_path / "w.npy", np.zeros(5, np.float32))
    with pytest.raises(MapFormatError, match=r"w\.npy: .*got shape \(5,\)"):
        read_map(tmp_path / "w.npy")


def test_object_and_pickled_npy_are_refused(tmp_path):
    obj = np.empty((2, 2), dtype=object)
    np.save(tmp_path / "o.npy", obj, allow_pickle=True)
    with pytest.raises(MapFormatError, match=r"o\.npy: holds a pickled/object array"):
        read_map(tmp_path / "o.npy")
    (tmp_path / "p.npy").write_bytes(pickle.dumps({"a": 1}))
    with pytest.raises(MapFormatError, match=r"p\.npy: holds a pickled/object array"):
        read_npy(tmp_path / "p.npy")


def test_npz_and_bool_npy_are_refused_as_maps(tmp_path):
    np.savez(tmp_path / "z.npz", a=np.zeros((2, 2)))
    (tmp_path / "z.npz").rename(tmp_path / "z.npy")
    with pytest.raises(MapFormatError, match=r"z\.npy: is an \.npz archive"):
        read_map(tmp_path / "z.npy")
    np.save(tmp_path / "b.npy", np.ones((2, 2), bool))
    with pytest.raises(MapFormatError, match=r"b\.npy: a map must hold real numbers, got dtype bool"):
        read_map(tmp_path / "b.npy")


# --------------------------------------------------------------------- generic


@pytest.mark.parametrize("name", ["gone.pfm", "gone.png", "gone.npy"])
def test_missing_file(tmp_path, name):
    with pytest.raises(MapFormatError, match=rf"{name.replace('.', '[.]')}: no such file"):
        read_map(tmp_path / name)


def test_unknown_extension(tmp_path):
    (tmp_path / "d.exr").write_bytes(b"x")
    with pytest.raises(MapFormatError, match=r"d\.exr: unknown map extension"):
        read_map(tmp_path / "d.exr")


def test_map_format_error_is_value_error():
    assert issubclass(MapFormatError, ValueError)


def test_find_map_order(tmp_path):
    assert find_map(tmp_path, ["a", "b"]) is None
    np.save(tmp_path / "b.npy", np.zeros((1, 1)))
    (tmp_path / "a.png").write_bytes(b"")
    (tmp_path / "a.pfm").write_bytes(b"")
    # names first, then extensions within a name: a.pfm beats a.png and b.npy
    assert find_map(tmp_path, ["a", "b"]) == tmp_path / "a.pfm"
    assert find_map(tmp_path, ["b", "a"]) == tmp_path / "b.npy"
    assert find_map(tmp_path, ["c", "a"], extensions=(".png",)) == tmp_path / "a.png"
    (tmp_path / "d.npy").mkdir()  # a directory is not a map
    assert find_map(tmp_path, ["d"]) is None


@pytest.mark.parametrize("bad", ["../a", "x/y", "..", ""])
def test_find_map_refuses_paths(tmp_path, bad):
    with pytest.raises(ValueError, match="plain file name"):
        find_map(tmp_path, [bad])


# --------------------------------------------------------------------- masks


def test_read_mask_png_and_npy(tmp_path):
    m = np.zeros((3, 4), np.uint8)
    m[0, 1] = 255
    m[2, 3] = 1
    cv2.imwrite(str(tmp_path / "s.png"), m)
    got = read_mask(tmp_path / "s.png")
    assert got.dtype == bool
    np.testing.assert_array_equal(got, m != 0)
    np.save(tmp_path / "u.npy", m)
    np.testing.assert_array_equal(read_mask(tmp_path / "u.npy"), m != 0)
    np.save(tmp_path / "b.npy", m != 0)
    np.testing.assert_array_equal(read_mask(tmp_path / "b.npy"), m != 0)


def test_read_mask_color_png_ignores_alpha(tmp_path):
    bgra = np.zeros((2, 2, 4), np.uint8)
    bgra[:, :, 3] = 255  # opaque everywhere: not sky
    bgra[1, 0, 1] = 200  # one coloured pixel: sky
    cv2.imwrite(str(tmp_path / "c.png"), bgra)
    np.testing.assert_array_equal(read_mask(tmp_path / "c.png"), [[False, False], [True, False]])


def test_read_mask_errors(tmp_path):
    np.save(tmp_path / "f.npy", np.zeros((2, 2), np.float32))
    with pytest.raises(MapFormatError, match=r"f\.npy: a mask must be bool or integer"):
        read_mask(tmp_path / "f.npy")
    with pytest.raises(MapFormatError, match=r"s\.png: no such file"):
        read_mask(tmp_path / "s.png")
    with pytest.raises(MapFormatError, match=r"s\.pfm: unknown mask extension"):
        read_mask(tmp_path / "s.pfm")
