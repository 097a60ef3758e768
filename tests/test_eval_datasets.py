"""Benchmark readers on tiny folders written here with the mapio writers (and by hand)."""

from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from stereo_data_engine.mapio import write_kitti_disparity, write_pfm
from train.datasets import (
    DatasetError,
    downscale_ground_truth,
    open_dataset,
    parse_dataset_spec,
    read_middlebury_calib,
)

H, W = 8, 12


def _img(seed: int, h: int = H, w: int = W, grey: bool = False) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if grey:
        return rng.integers(0, 256, (h, w), dtype=np.uint8)
    return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)


def _write_rgb(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    bgr = rgb if rgb.ndim == 2 else cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    assert cv2.imwrite(str(path), bgr)


def _gt(h: int = H, w: int = W) -> np.ndarray:
    gt = (np.arange(h * w, dtype=np.float32).reshape(h, w) % 17) + 0.25
    gt[0, 0] = np.inf  # unknown in Middlebury/ETH3D PFMs
    return gt


def _mask(h: int = H, w: int = W) -> np.ndarray:
    m = np.full((h, w), 255, np.uint8)
    m[1, :] = 128  # occluded
    m[2, 3] = 0  # no ground truth
    return m


def _scene(d: Path, seed: int, *, calib: str | None = "ndisp=64\nbaseline=193.001\ncam0=[1 0 2; 0 1 3; 0 0 1]\n",
           h: int = H, w: int = W, gt: np.ndarray | None = None, mask: np.ndarray | None = None, grey=False) -> None:
    _write_rgb(d / "im0.png", _img(seed, h, w, grey))
    _write_rgb(d / "im1.png", _img(seed + 1, h, w, grey))
    write_pfm(d / "disp0GT.pfm", _gt(h, w) if gt is None else gt)
    cv2.imwrite(str(d / "mask0nocc.png"), _mask(h, w) if mask is None else mask)
    if calib is not None:
        (d / "calib.txt").write_text(calib)


# --- PFM, exactly as the format defines it ------------------------------------


def test_pfm_bottom_up_rows_and_endianness_read_by_the_middlebury_reader(tmp_path):
    """A PFM written by hand (not by mapio): rows bottom to top, big-endian (scale +1)."""
    scene = tmp_path / "trainingF" / "Hand"
    _scene(scene, 0, h=2, w=3, mask=np.full((2, 3), 255, np.uint8))
    top, bottom = [1.0, 2.0, float("inf")], [4.0, 5.0, 6.5]
    body = struct.pack(">6f", *(bottom + top))  # the bottom row comes first on disk
    (scene / "disp0GT.pfm").write_bytes(b"Pf\n3 2\n1.0\n" + body)
    sample = open_dataset(f"middlebury-F:{tmp_path}").load("Hand")
    np.testing.assert_array_equal(sample.gt[1], bottom)
    np.testing.assert_array_equal(sample.gt[0, :2], top[:2])
    assert np.isnan(sample.gt[0, 2])  # inf = unknown -> NaN
    assert sample.gt.dtype == np.float32


@pytest.mark.parametrize("little", [True, False])
def test_pfm_round_trip_through_the_folder_reader(tmp_path, little):
    gt = np.random.default_rng(0).uniform(0, 90, (H, W)).astype(np.float32)
    gt[3, 4] = np.nan
    _write_rgb(tmp_path / "left" / "a.png", _img(0))
    _write_rgb(tmp_path / "right" / "a.png", _img(1))
    (tmp_path / "disparity").mkdir()
    write_pfm(tmp_path / "disparity" / "a.pfm", gt, little_endian=little)
    s = open_dataset(f"folder:{tmp_path}").load("a")
    np.testing.assert_array_equal(s.gt, gt)  # bit-exact, NaN where NaN
    assert s.nonocc is None


# --- Middlebury -----------------------------------------------------------------


def test_middlebury_full_resolution(tmp_path):
    _scene(tmp_path / "MiddEval3" / "trainingF" / "Adirondack", 0)
    _scene(tmp_path / "MiddEval3" / "trainingF" / "Motorcycle", 5)
    ds = open_dataset(f"middlebury-F:{tmp_path / 'MiddEval3'}")
    assert ds.kind == "middlebury-F" and ds.names == ["Adirondack", "Motorcycle"] and len(ds) == 2
    name, left, right, gt, nonocc = ds.load("Adirondack")  # unpacks as the 5-tuple
    assert name == "Adirondack"
    np.testing.assert_array_equal(left, _img(0))  # RGB, not OpenCV's BGR
    np.testing.assert_array_equal(right, _img(1))
    assert left.dtype == np.uint8 and left.shape == (H, W, 3)
    expected = _gt()
    assert np.isnan(gt[0, 0]) and np.array_equal(gt[np.isfinite(expected)], expected[np.isfinite(expected)])
    np.testing.assert_array_equal(nonocc, _mask() == 255)  # 128 (occluded) and 0 are not non-occluded
    assert ds.load("Adirondack").max_disparity == 64.0
    assert [s.name for s in ds] == ["Adirondack", "Motorcycle"]


def test_middlebury_half_from_full_resolution_scenes(tmp_path):
    gt = np.full((H, W), 20.0, np.float32)
    gt[0:2, 0:2] = [[20.0, 20.0], [20.0, np.inf]]  # a block with an unknown pixel
    gt[0:2, 2:4] = [[10.0, 30.0], [10.0, 30.0]]  # a block across a discontinuity (span 20 > 2 px)
    gt[2:4, 0:2] = [[21.0, 22.0], [21.0, 22.0]]  # span 1 <= 2: mean 21.5 -> 10.75 px at H
    mask = np.full((H, W), 255, np.uint8)
    mask[5, 5] = 128  # occludes the block (2, 2) at H
    _scene(tmp_path / "Scene", 0, gt=gt, mask=mask)
    ds = open_dataset(f"middlebury:{tmp_path}", resolution="H")
    assert ds.kind == "middlebury-H" and ds.info["downscale_factor"] == 2 and ds.info["source_resolution"] == "F"
    s = ds.load("Scene")
    assert s.left.shape == (H // 2, W // 2, 3) and s.gt.shape == (H // 2, W // 2)
    assert np.isnan(s.gt[0, 0]) and np.isnan(s.gt[0, 1])
    assert s.gt[1, 0] == pytest.approx(10.75)
    assert s.gt[3, 5] == pytest.approx(10.0)  # 20 px at full resolution is 10 px at half
    assert not s.nonocc[2, 2] and s.nonocc[3, 3] and not s.nonocc[0, 0]
    assert s.max_disparity == 32.0  # ndisp 64 at F
    # The area-averaged left image equals OpenCV's INTER_AREA of the full one.
    np.testing.assert_array_equal(s.left, cv2.resize(_img(0), (W // 2, H // 2), interpolation=cv2.INTER_AREA))


def test_middlebury_prefers_the_official_folder_of_the_resolution(tmp_path):
    _scene(tmp_path / "trainingF" / "S", 0, h=16, w=24)
    _scene(tmp_path / "trainingQ" / "S", 3, h=4, w=6)
    q = open_dataset(f"middlebury-Q:{tmp_path}")
    assert q.info["downscale_factor"] == 1 and q.load("S").gt.shape == (4, 6)
    h = open_dataset(f"middlebury-H:{tmp_path}")  # no trainingH: trainingF downscaled by 2
    assert h.info["source_resolution"] == "F" and h.load("S").gt.shape == (8, 12)
    with pytest.raises(DatasetError, match="say which resolution"):
        open_dataset(f"middlebury:{tmp_path}")
    with pytest.raises(DatasetError, match="finer resolution"):
        open_dataset(f"middlebury-F:{tmp_path / 'trainingQ'}")  # cannot upsample
    _scene(tmp_path / "two" / "trainingF" / "S", 0, h=16, w=24)
    _scene(tmp_path / "two" / "trainingH" / "S", 1, h=8, w=12)
    q2 = open_dataset(f"middlebury-Q:{tmp_path / 'two'}")  # the closest finer folder: H, halved
    assert (q2.info["source_resolution"], q2.info["downscale_factor"]) == ("H", 2)
    assert q2.load("S").gt.shape == (4, 6) and q2.load("S").max_disparity == 32.0


def test_middlebury_errors(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="not a Middlebury 2014 folder"):
        open_dataset(f"middlebury-H:{tmp_path / 'empty'}")
    _scene(tmp_path / "nogt" / "S", 0)
    (tmp_path / "nogt" / "S" / "disp0GT.pfm").unlink()
    with pytest.raises(DatasetError, match=r"missing S/disp0GT.pfm"):
        open_dataset(f"middlebury-F:{tmp_path / 'nogt'}")
    (tmp_path / "calib.txt").write_text("ndisp\n")
    with pytest.raises(DatasetError, match="key=value"):
        read_middlebury_calib(tmp_path / "calib.txt")
    (tmp_path / "calib.txt").write_text("ndisp=280\nvmin=23\ncam0=[1 0 0]\n")
    assert read_middlebury_calib(tmp_path / "calib.txt") == {"ndisp": 280.0, "vmin": 23.0, "cam0": "[1 0 0]"}


def test_downscale_ground_truth_without_mask():
    gt = np.full((5, 5), 8.0, np.float32)  # odd size: the last row/column are dropped
    out, mask = downscale_ground_truth(gt, None, 2)
    assert out.shape == (2, 2) and mask is None and np.all(out == 4.0)


# --- ETH3D --------------------------------------------------------------------------


def test_eth3d_single_folder_and_release_layout(tmp_path):
    _scene(tmp_path / "flat" / "delivery_area_1l", 0, calib=None, grey=True)
    s = open_dataset(f"eth3d:{tmp_path / 'flat'}").load("delivery_area_1l")
    assert s.left.shape == (H, W, 3) and np.array_equal(s.left[..., 0], s.left[..., 2])  # grey -> 3 channels
    assert s.nonocc is not None and s.nonocc.sum() == (_mask() == 255).sum()

    rel = tmp_path / "release"
    _write_rgb(rel / "two_view_training" / "playground_1l" / "im0.png", _img(2))
    _write_rgb(rel / "two_view_training" / "playground_1l" / "im1.png", _img(3))
    (rel / "two_view_training_gt" / "playground_1l").mkdir(parents=True)
    write_pfm(rel / "two_view_training_gt" / "playground_1l" / "disp0GT.pfm", _gt())
    for root in (rel, rel / "two_view_training"):
        ds = open_dataset(f"eth3d:{root}")
        assert ds.names == ["playground_1l"]
        s = ds.load("playground_1l")
        assert s.nonocc is None and np.isnan(s.gt[0, 0])
        np.testing.assert_array_equal(s.left, _img(2))


def test_eth3d_errors(tmp_path):
    with pytest.raises(DatasetError, match="not an ETH3D two-view folder"):
        open_dataset(f"eth3d:{tmp_path}")
    _write_rgb(tmp_path / "s" / "im0.png", _img(0))
    _write_rgb(tmp_path / "s" / "im1.png", _img(1))
    with pytest.raises(DatasetError, match="disp0GT.pfm"):
        open_dataset(f"eth3d:{tmp_path}")


# --- KITTI ----------------------------------------------------------------------------

KITTI_DIRS = {2012: ("colored_0", "colored_1", "disp_occ", "disp_noc"),
              2015: ("image_2", "image_3", "disp_occ_0", "disp_noc_0")}


def _kitti(root: Path, year: int, names=("000000_10", "000001_10")) -> dict[str, np.ndarray]:
    left_dir, right_dir, occ_dir, noc_dir = KITTI_DIRS[year]
    gts = {}
    for i, name in enumerate(names):
        _write_rgb(root / left_dir / f"{name}.png", _img(10 + i))
        _write_rgb(root / right_dir / f"{name}.png", _img(20 + i))
        occ = np.full((H, W), 12.25 + i, np.float32)  # exact in 1/256 px
        occ[0, :] = np.nan  # no label
        noc = occ.copy()
        noc[:, :2] = np.nan  # occluded
        (root / occ_dir).mkdir(parents=True, exist_ok=True)
        (root / noc_dir).mkdir(parents=True, exist_ok=True)
        write_kitti_disparity(root / occ_dir / f"{name}.png", occ)
        write_kitti_disparity(root / noc_dir / f"{name}.png", noc)
        gts[name] = occ
    _write_rgb(root / left_dir / "000000_11.png", _img(99))  # second frames have no ground truth
    return gts


@pytest.mark.parametrize("year", [2012, 2015])
def test_kitti(tmp_path, year):
    gts = _kitti(tmp_path / "training", year)
    ds = open_dataset(f"kitti{year}:{tmp_path}")  # the parent of training/ works too
    assert ds.kind == f"kitti{year}" and ds.names == ["000000_10", "000001_10"]
    s = ds.load("000001_10")
    np.testing.assert_array_equal(s.gt, gts["000001_10"])
    assert s.gt[3, 3] == 13.25
    expected_nonocc = np.isfinite(gts["000001_10"])
    expected_nonocc[:, :2] = False
    np.testing.assert_array_equal(s.nonocc, expected_nonocc)
    np.testing.assert_array_equal(s.left, _img(11))


def test_kitti_16bit_png_by_hand(tmp_path):
    """A disparity PNG written with OpenCV (not mapio): code / 256, 0 = unknown."""
    gts = _kitti(tmp_path, 2015, names=("000000_10",))
    code = np.full((H, W), 3200, np.uint16)  # 12.5 px
    code[2, 2] = 0
    code[2, 3] = 65535
    assert cv2.imwrite(str(tmp_path / "disp_occ_0" / "000000_10.png"), code)
    s = open_dataset(f"kitti2015:{tmp_path}").load("000000_10")
    assert s.gt[0, 0] == 12.5 and np.isnan(s.gt[2, 2]) and s.gt[2, 3] == pytest.approx(65535 / 256)
    assert gts  # written


def test_kitti_errors(tmp_path):
    with pytest.raises(DatasetError, match=r"not a KITTI 2015 folder \(no image_2/\)"):
        open_dataset(f"kitti2015:{tmp_path}")
    _kitti(tmp_path / "k12", 2012)
    with pytest.raises(DatasetError, match=r"not a KITTI 2015 folder \(no image_2/\)"):
        open_dataset(f"kitti2015:{tmp_path / 'k12'}")  # a 2012 folder named as 2015
    _kitti(tmp_path / "k15", 2015)
    (tmp_path / "k15" / "image_3" / "000001_10.png").unlink()
    with pytest.raises(DatasetError, match="image_3/000001_10.png"):
        open_dataset(f"kitti2015:{tmp_path / 'k15'}")
    for f in (tmp_path / "k15" / "disp_occ_0").iterdir():
        f.unlink()
    (tmp_path / "k15" / "disp_occ_0").rmdir()
    with pytest.raises(DatasetError, match="no ground truth"):
        open_dataset(f"kitti2015:{tmp_path / 'k15'}")


# --- generic folder -----------------------------------------------------------------


def test_folder_with_masks_and_errors(tmp_path):
    for stem in ("b", "a"):
        _write_rgb(tmp_path / "left" / f"{stem}.png", _img(0))
        _write_rgb(tmp_path / "right" / f"{stem}.jpg", _img(1))
    (tmp_path / "disparity").mkdir()
    write_pfm(tmp_path / "disparity" / "a.pfm", np.full((H, W), 3.0, np.float32))
    with pytest.raises(DatasetError, match="no disparity map .* for b"):
        open_dataset(f"folder:{tmp_path}")
    write_pfm(tmp_path / "disparity" / "b.pfm", np.full((H, W + 1), 3.0, np.float32))
    ds = open_dataset(f"folder:{tmp_path}")
    assert ds.names == ["a", "b"]
    with pytest.raises(DatasetError, match="left image is"):
        ds.load("b")  # a map of another size
    (tmp_path / "nonocc").mkdir()
    cv2.imwrite(str(tmp_path / "nonocc" / "a.png"), np.eye(H, W, dtype=np.uint8) * 255)
    s = ds.load("a")
    assert s.nonocc.sum() == H and s.nonocc[2, 2]
    with pytest.raises(KeyError):
        ds.load("zzz")
    assert ds.limit(1).names == ["a"]
    with pytest.raises(DatasetError, match=r"no right/"):
        (tmp_path / "other" / "left").mkdir(parents=True)
        open_dataset(f"folder:{tmp_path / 'other'}")


# --- SceneFlow --------------------------------------------------------------------------


def test_sceneflow_subsets_passes_names_and_published_focal(tmp_path):
    """Released layout: frames_<pass>pass/<path>/{left,right}/<id>.png + disparity/<path>/left/<id>.pfm."""
    from train.datasets import sceneflow_focal_px

    pairs = {("FlyingThings3D", "TRAIN/A/0000", "0006"): 0, ("Driving", "15mm_focallength/scene_forwards/fast", "0001"): 5}
    for (subset, path, frame), seed in pairs.items():
        for frames_pass in ("clean", "final"):
            for i, eye in enumerate(("left", "right")):
                _write_rgb(tmp_path / subset / f"frames_{frames_pass}pass" / path / eye / f"{frame}.png",
                           _img(seed + i + (10 if frames_pass == "final" else 0)))
        (tmp_path / subset / "disparity" / path / "left").mkdir(parents=True)
        write_pfm(tmp_path / subset / "disparity" / path / "left" / f"{frame}.pfm", _gt() + seed)
    ds = open_dataset(f"sceneflow:{tmp_path}")
    assert ds.kind == "sceneflow-clean"
    assert ds.names == ["Driving/15mm_focallength/scene_forwards/fast/0001", "FlyingThings3D/TRAIN/A/0000/0006"]
    s = ds.load("FlyingThings3D/TRAIN/A/0000/0006")
    np.testing.assert_array_equal(s.left, _img(0))
    np.testing.assert_array_equal(s.gt[1:], _gt()[1:])  # rows top to bottom (the PFM stores them bottom-up)
    assert np.isnan(s.gt[0, 0]) and s.nonocc is None  # inf = unknown; SceneFlow has no non-occluded mask
    final = open_dataset(f"sceneflow-final:{tmp_path / 'FlyingThings3D'}")  # one subset folder itself
    assert final.names == ["FlyingThings3D/TRAIN/A/0000/0006"]
    np.testing.assert_array_equal(final.load(final.names[0]).left, _img(10))
    assert [sceneflow_focal_px(n) for n in ds.names] == [450.0, 1050.0]
    assert parse_dataset_spec(f"sceneflow:{tmp_path}") == ("sceneflow", tmp_path, "clean")
    (tmp_path / "Driving" / "disparity" / "15mm_focallength" / "scene_forwards" / "fast" / "left" / "0001.pfm").unlink()
    with pytest.raises(DatasetError, match="missing Driving/disparity/15mm_focallength"):
        open_dataset(f"sceneflow:{tmp_path}")
    with pytest.raises(DatasetError, match="not a SceneFlow folder"):
        open_dataset(f"sceneflow:{tmp_path / 'Driving' / 'disparity'}")
    with pytest.raises(DatasetError, match="only Middlebury"):
        parse_dataset_spec(f"sceneflow:{tmp_path}", resolution="H")


# --- SPEC -------------------------------------------------------------------------------


def test_parse_dataset_spec(tmp_path):
    assert parse_dataset_spec(f"middlebury-H:{tmp_path}") == ("middlebury", tmp_path, "H")
    assert parse_dataset_spec(f"Middlebury:{tmp_path}", resolution="q") == ("middlebury", tmp_path, "Q")
    assert parse_dataset_spec(f"KITTI2015:{tmp_path}") == ("kitti2015", tmp_path, None)
    with pytest.raises(DatasetError, match="unknown kind"):
        parse_dataset_spec(f"sintel:{tmp_path}")
    with pytest.raises(DatasetError, match="KIND:DIR"):
        parse_dataset_spec("kitti2015")
    with pytest.raises(DatasetError, match="but --resolution is Q"):
        parse_dataset_spec(f"middlebury-H:{tmp_path}", resolution="Q")
    with pytest.raises(DatasetError, match="only Middlebury"):
        parse_dataset_spec(f"eth3d:{tmp_path}", resolution="H")
    with pytest.raises(DatasetError, match="does not exist"):
        open_dataset(f"eth3d:{tmp_path / 'missing'}")
