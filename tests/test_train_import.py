"""sde import sceneflow | middlebury | eth3d | kitti2012 | kitti2015: tiny trees in each release's layout, imported, read back by the training loader and decode_sample within half a disp_scale step, with the camera, names and resume the importer promises."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from cli.import_cmd import import_app
from stereo_data_engine.inspect.validate import validate_output
from stereo_data_engine.mapio import write_kitti_disparity, write_pfm
from stereo_data_engine.output.sample_format import MaskFlag, decode_sample
from stereo_data_engine.output.shards import iter_stored_samples
from train.benchmark_import import BenchmarkSource
from train.datasets import open_dataset
from train.loader import AugmentConfig, CuratedShards, Reader
from train.shard_import import import_shards

H, W = 16, 24


def _rgb(seed: int, h: int = H, w: int = W) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _write_image(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img if img.ndim == 2 else img[..., ::-1])


def _disparity(seed: int, h: int = H, w: int = W) -> np.ndarray:
    """A smooth ramp (so 2x2 blocks stay within 1 px: Middlebury's downscale keeps
    them), one unknown pixel (inf) and one beyond 16 bits at scale 64 (clipped)."""
    y, x = np.mgrid[0:h, 0:w]
    d = (3.0 + 0.37 * x + 0.21 * y + 0.013 * seed).astype(np.float32)
    d[0, 0] = np.inf
    d[h - 1, w - 1] = 1500.0
    return d


def _cli(*args: str):
    return CliRunner().invoke(import_app, [str(a) for a in args])


def _summary(result) -> dict:
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout[result.stdout.index("{"):])


def _check_round_trip(out: Path, spec: str, family: str, scale: float = 64.0) -> list[dict]:
    """Every stored sample against the eval reader's pair: names as the contract,
    disparity within half a step over every labelled pixel that fits, TEACHER_VALID
    exactly there, the loader supervising exactly those pixels; ``sde validate`` ok.
    Returns the metadata in order."""
    ds = open_dataset(spec)
    decoded = [decode_sample(raw) for raw in iter_stored_samples(out)]
    assert [d["meta"]["source"] for d in decoded] == [f"{family}/{n}" for n in ds.names]
    assert [d["meta"]["frame_index"] for d in decoded] == list(range(len(ds.names)))  # the position in sorted order
    stream = CuratedShards(str(out / "shard-*.tar"), augment=AugmentConfig.off(crop=None), shuffle_buffer=0)
    loaded = [s for s, _ in itertools.islice(stream.reader_samples(Reader(0, 1, 0, 1), (0, 0)), len(decoded))]
    for d, trained, name in zip(decoded, loaded, ds.names):
        truth = ds.load(name)
        fits = np.isfinite(truth.gt) & (truth.gt > 0) & (truth.gt <= 65535 / scale)
        assert fits.any() and not fits.all()
        assert np.abs(d["disparity"][fits] - truth.gt[fits]).max() <= 0.5 / scale + 1e-5
        assert np.isnan(d["disparity"][~fits]).all()
        assert np.array_equal(d["flags"], np.where(fits, int(MaskFlag.TEACHER_VALID), 0))
        assert np.array_equal(d["left"], truth.left) and np.array_equal(d["right"], truth.right)  # lossless
        # The default supervision: normal_check "skipped" keeps every teacher-valid pixel.
        assert np.array_equal(trained["valid"][0].numpy(), fits)
        assert np.abs(trained["disparity"][0].numpy()[fits] - truth.gt[fits]).max() <= 0.5 / scale + 1e-5
        meta = d["meta"]
        assert meta["teacher"]["kind"] == "imported" and meta["teacher"]["spec"] == family
        assert Path(meta["teacher"]["path"]).is_file() and meta["normal_check"] == "skipped"
    report = validate_output(out)
    assert report["ok"], report["problems"]
    assert report["samples_checked"] == len(ds.names)
    return [d["meta"] for d in decoded]


# --- SceneFlow ------------------------------------------------------------------------------------


def _sceneflow_tree(root: Path) -> None:
    """FlyingThings3D (clean and final pass) and Driving (a 15 mm scene, clean only)."""
    pairs = [("FlyingThings3D", "TRAIN/A/0000", "0006", ("clean", "final")),
             ("FlyingThings3D", "TRAIN/A/0000", "0007", ("clean", "final")),
             ("Driving", "15mm_focallength/scene_forwards/fast", "0001", ("clean",))]
    for i, (subset, path, frame, passes) in enumerate(pairs):
        for p, frames_pass in enumerate(passes):
            for e, eye in enumerate(("left", "right")):
                _write_image(root / subset / f"frames_{frames_pass}pass" / path / eye / f"{frame}.png",
                             _rgb(100 * i + 10 * p + e))
        disp = root / subset / "disparity" / path / "left" / f"{frame}.pfm"
        disp.parent.mkdir(parents=True, exist_ok=True)
        write_pfm(disp, _disparity(i))


def test_sceneflow_import_round_trip_camera_resume_and_workers(tmp_path):
    _sceneflow_tree(tmp_path / "sf")
    summary = _summary(_cli("sceneflow", tmp_path / "sf", "--out", tmp_path / "a", "--per-shard", "2", "--json"))
    assert summary["pairs"] == 3 and summary["shards_written"] == 2 and summary["clipped"] == 3
    metas = _check_round_trip(tmp_path / "a", f"sceneflow:{tmp_path / 'sf'}", "sceneflow")
    assert [m["source"] for m in metas] == ["sceneflow/Driving/15mm_focallength/scene_forwards/fast/0001",
                                            "sceneflow/FlyingThings3D/TRAIN/A/0000/0006",
                                            "sceneflow/FlyingThings3D/TRAIN/A/0000/0007"]
    for meta, focal in zip(metas, (450.0, 1050.0, 1050.0)):
        assert meta["K"] == [[focal, 0, (W - 1) / 2], [0, focal, (H - 1) / 2], [0, 0, 1]]
        assert meta["intrinsics_source"] == "published" and meta["baseline_m"] is None
        assert meta["teacher"]["params"]["pass"] == "clean"
    before = {p.name: p.read_bytes() for p in (tmp_path / "a").iterdir()}
    again = _summary(_cli("sceneflow", tmp_path / "sf", "--out", tmp_path / "a", "--per-shard", "2", "--json"))
    assert again["shards_written"] == 0 and again["shards_skipped"] == 2
    assert {p.name: p.read_bytes() for p in (tmp_path / "a").iterdir()} == before  # index.json included
    _summary(_cli("sceneflow", tmp_path / "sf", "--out", tmp_path / "b", "--per-shard", "2", "-j", "2", "--json"))
    for name in ("shard-000000.tar", "shard-000001.tar", "index.json"):
        assert (tmp_path / "b" / name).read_bytes() == before[name]
    # The final pass: only the subset that has one; same names, the final pass's pixels.
    final = _summary(_cli("sceneflow", tmp_path / "sf", "--pass", "final", "--out", tmp_path / "f", "--json"))
    assert final["pairs"] == 2
    metas = _check_round_trip(tmp_path / "f", f"sceneflow-final:{tmp_path / 'sf'}", "sceneflow")
    assert metas[0]["teacher"]["params"]["pass"] == "final"


def test_a_resumed_import_refuses_other_options(tmp_path):
    _sceneflow_tree(tmp_path / "sf")
    _summary(_cli("sceneflow", tmp_path / "sf", "--out", tmp_path / "a", "--json"))
    other = _cli("sceneflow", tmp_path / "sf", "--out", tmp_path / "a", "--disp-scale", "100")
    assert other.exit_code == 2 and "holds another import" in other.output
    shards = _cli("eth3d", tmp_path / "sf", "--out", tmp_path / "a")  # a wrong folder fails before the claim
    assert shards.exit_code == 2 and "not an ETH3D two-view folder" in shards.output


def test_sde_eval_reads_a_sceneflow_folder(tmp_path):
    from train.evaluate import evaluate

    _sceneflow_tree(tmp_path / "sf")
    result = evaluate(["sgbm"], f"sceneflow:{tmp_path / 'sf'}", device="cpu", max_disparity=16)
    assert result.summary["sgbm"]["all"]["n_images"] == 3 and result.summary["sgbm"]["n_failed"] == 0


# --- Middlebury, ETH3D ------------------------------------------------------------------------------


CALIB = ("cam0=[100 0 11.5; 0 100 7.5; 0 0 1]\ncam1=[100 0 13.5; 0 100 7.5; 0 0 1]\ndoffs=2\nbaseline=160\n"
         "width=24\nheight=16\nndisp=32\n")


def _scene(d: Path, seed: int, calib: str = CALIB, grey: bool = False) -> None:
    for name, s in (("im0.png", seed), ("im1.png", seed + 1)):
        img = _rgb(s)
        _write_image(d / name, img[..., 0] if grey else img)
    write_pfm(d / "disp0GT.pfm", _disparity(seed))
    mask = np.full((H, W), 255, np.uint8)
    mask[:, :3] = 128  # occluded: still ground truth
    cv2.imwrite(str(d / "mask0nocc.png"), mask)
    (d / "calib.txt").write_text(calib)


def test_middlebury_import_k_and_baseline_scaled_to_the_resolution(tmp_path):
    for i, scene in enumerate(("Adirondack", "Jadeplant")):
        _scene(tmp_path / "MiddEval3" / "trainingF" / scene, 10 * i)
    root = tmp_path / "MiddEval3"
    full = _summary(_cli("middlebury", root, "--resolution", "F", "--out", tmp_path / "F", "--json"))
    assert full["pairs"] == 2
    metas = _check_round_trip(tmp_path / "F", f"middlebury-F:{root}", "middlebury")
    assert [m["source"] for m in metas] == ["middlebury/Adirondack", "middlebury/Jadeplant"]
    assert metas[0]["K"] == [[100, 0, 11.5], [0, 100, 7.5], [0, 0, 1]]
    assert metas[0]["baseline_m"] == pytest.approx(0.16) and metas[0]["intrinsics_source"] == "calibration"
    params = metas[0]["teacher"]["params"]
    assert params["doffs_px"] == 2 and params["downscale_factor"] == 1
    labelled = np.isfinite(_disparity(0)) & (_disparity(0) > 0)
    assert params["nonocc_fraction"] == pytest.approx(labelled[:, 3:].sum() / labelled.sum())
    # H from trainingF: the reader averages 2x2 blocks; K follows the blocks' centres.
    _summary(_cli("middlebury", root, "--resolution", "h", "--out", tmp_path / "H", "--json"))
    metas = _check_round_trip(tmp_path / "H", f"middlebury-H:{root}", "middlebury")
    assert metas[0]["K"] == [[50, 0, 5.5], [0, 50, 3.5], [0, 0, 1]] and (metas[0]["width"], metas[0]["height"]) == (12, 8)
    assert metas[0]["baseline_m"] == pytest.approx(0.16)
    assert metas[0]["teacher"]["params"]["doffs_px"] == 1 and metas[0]["teacher"]["params"]["resolution"] == "H"
    bad = _cli("middlebury", root, "--resolution", "X", "--out", tmp_path / "x")
    assert bad.exit_code == 2 and "--resolution 'X'" in bad.output


def test_eth3d_import_grey_views_and_calibration(tmp_path):
    calib = CALIB.replace("baseline=160", "baseline=59.9133").replace("doffs=2", "doffs=0")
    for i, scene in enumerate(("delivery_area_1l", "electro_1l")):
        _scene(tmp_path / "eth" / scene, 5 * i, calib=calib, grey=True)
    _summary(_cli("eth3d", tmp_path / "eth", "--out", tmp_path / "o", "--json"))
    metas = _check_round_trip(tmp_path / "o", f"eth3d:{tmp_path / 'eth'}", "eth3d")
    assert [m["source"] for m in metas] == ["eth3d/delivery_area_1l", "eth3d/electro_1l"]
    assert metas[1]["K"] == [[100, 0, 11.5], [0, 100, 7.5], [0, 0, 1]]
    assert metas[1]["baseline_m"] == pytest.approx(0.0599133)
    _scene(tmp_path / "eth" / "facade_1s", 9, calib=calib)  # a set that grew: listed afresh by the next import
    assert _summary(_cli("eth3d", tmp_path / "eth", "--out", tmp_path / "o2", "--json"))["pairs"] == 3


def test_calib_that_contradicts_the_images_is_refused(tmp_path):
    _scene(tmp_path / "eth" / "s", 0, calib=CALIB.replace("width=24", "width=30"))
    result = _cli("eth3d", tmp_path / "eth", "--out", tmp_path / "o")
    assert result.exit_code == 2 and "width=30, but the image is 24 px" in result.output


# --- KITTI ---------------------------------------------------------------------------------------------


def _kitti_tree(base: Path, year: int) -> None:
    left, right, occ, noc = {2012: ("colored_0", "colored_1", "disp_occ", "disp_noc"),
                             2015: ("image_2", "image_3", "disp_occ_0", "disp_noc_0")}[year]
    for i in range(2):
        name = f"{i:06d}_10"
        _write_image(base / left / f"{name}.png", _rgb(i))
        _write_image(base / right / f"{name}.png", _rgb(i + 7))
        d = _disparity(i)
        d[::3] = np.nan  # sparse, as LiDAR ground truth
        d[H - 1, W - 1] = 7.0  # KITTI's 16-bit PNG holds 255.99 px at most
        for folder, gt in ((occ, d), (noc, np.where(np.arange(W) >= 4, d, np.nan))):
            (base / folder).mkdir(parents=True, exist_ok=True)
            write_kitti_disparity(base / folder / f"{name}.png", gt)
    calib_dir, (p2, p3) = {2012: ("calib", ("P2", "P3")), 2015: ("calib_cam_to_cam", ("P_rect_02", "P_rect_03"))}[year]
    (base / calib_dir).mkdir()
    # fx 700, cx 11, cy 7.5; the right camera 0.54 m to the right: P[0, 3] = -fx * 0.54 (+ a common offset)
    (base / calib_dir / "000000.txt").write_text(
        f"{p2}: 700 0 11 35 0 700 7.5 0.2 0 0 1 0.003\n{p3}: 700 0 11 -343 0 700 7.5 2.4 0 0 1 0.003\n")


@pytest.mark.parametrize("year", [2012, 2015])
def test_kitti_import_sparse_ground_truth_and_optional_calibration(tmp_path, year):
    _kitti_tree(tmp_path / "kitti" / "training", year)
    _summary(_cli(f"kitti{year}", tmp_path / "kitti", "--out", tmp_path / "o", "--per-shard", "1", "--json"))
    metas = _check_round_trip(tmp_path / "o", f"kitti{year}:{tmp_path / 'kitti'}", f"kitti{year}")
    assert [m["source"] for m in metas] == [f"kitti{year}/000000_10", f"kitti{year}/000001_10"]
    assert metas[0]["K"] == [[700, 0, 11], [0, 700, 7.5], [0, 0, 1]] and metas[0]["intrinsics_source"] == "calibration"
    assert metas[0]["baseline_m"] == pytest.approx(0.54)
    assert metas[1]["intrinsics_source"] == "assumed_fov" and metas[1]["baseline_m"] is None  # no calib file
    assert metas[0]["teacher"]["params"]["nonocc_fraction"] < 1


# --- wrong folders -----------------------------------------------------------------------------------


@pytest.mark.parametrize("family, message", [
    ("sceneflow", "not a SceneFlow folder"), ("eth3d", "not an ETH3D two-view folder"),
    ("kitti2012", "not a KITTI 2012 folder"), ("kitti2015", "not a KITTI 2015 folder"),
    ("middlebury", "not a Middlebury 2014 folder"),
])
def test_a_wrong_folder_is_a_clear_error_and_writes_nothing(tmp_path, family, message):
    (tmp_path / "empty").mkdir()
    extra = ["--resolution", "Q"] if family == "middlebury" else []
    for root, text in ((tmp_path / "empty", message), (tmp_path / "none", "does not exist")):
        result = _cli(family, root, *extra, "--out", tmp_path / "out")
        assert result.exit_code == 2 and text in result.output, result.output
        assert not (tmp_path / "out").exists()


def test_sceneflow_wrong_pass_and_incomplete_folder(tmp_path):
    _sceneflow_tree(tmp_path / "sf")
    for eye in ("left", "right"):
        _write_image(tmp_path / "d" / "Driving" / "frames_finalpass" / "x" / eye / "0001.png", _rgb(0))
    (tmp_path / "d" / "Driving" / "disparity").mkdir()
    result = _cli("sceneflow", tmp_path / "d", "--out", tmp_path / "o")
    assert result.exit_code == 2 and "it has frames_finalpass/: choose that pass" in result.output
    result = _cli("sceneflow", tmp_path / "d", "--pass", "final", "--out", tmp_path / "o")
    assert result.exit_code == 2 and "missing Driving/disparity/x/left/0001.pfm" in result.output
    assert not (tmp_path / "o").exists()
    assert _cli("sceneflow", tmp_path / "sf", "--pass", "dirty", "--out", tmp_path / "o").exit_code == 2


def test_import_shards_refuses_a_folder_of_other_shards(tmp_path):
    _sceneflow_tree(tmp_path / "sf")
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "shard-000000.tar").write_bytes(b"")
    with pytest.raises(ValueError, match="not an import's"):
        import_shards(BenchmarkSource("sceneflow", str(tmp_path / "sf"), "clean"), tmp_path / "o")
