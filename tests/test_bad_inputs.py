"""Bad inputs: each gets a clear one-line reason, the run goes on, nothing written is lost."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from cli.main import app
from stereo_data_engine.synthetic import write_demo_clip, write_image_pair_folder

runner = CliRunner()


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    return write_demo_clip(tmp_path_factory.mktemp("clip"), width=256, height=160, num_frames=6, seed=5,
                           duplicate_frames=(), blurred_frames=())


def _rows(out: Path) -> list[dict]:
    return [r for p in sorted(out.glob("*.frames.parquet")) for r in pq.read_table(p).to_pylist()]


def _curate(*args: str):
    return runner.invoke(app, ["curate", "--stride", "2", *args])


def test_broken_sources_are_error_rows_and_exit_1(clip, tmp_path):
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"\x00not a video\x00" * 500)
    truncated = tmp_path / "truncated.mp4"
    truncated.write_bytes(clip.video.read_bytes()[: clip.video.stat().st_size // 3])
    missing = tmp_path / "missing.mp4"
    out = tmp_path / "out"
    result = _curate(str(junk), str(clip.video), str(truncated), str(missing), "--out", str(out),
                     "--fov-deg", "60", "--min-consistent", "0")
    assert result.exit_code == 1, result.output
    rows = _rows(out)
    by_source = {}
    for r in rows:
        by_source.setdefault(Path(r["source"]).name, []).append(r)
    assert [r["status"] for r in by_source["junk.mp4"]] == ["error"]
    assert "cannot open as video" in by_source["junk.mp4"][0]["reason"]
    assert "no such file" in by_source["missing.mp4"][0]["reason"]
    assert any(r["status"] == "error" for r in by_source["truncated.mp4"])
    assert all(r["status"] != "error" for r in by_source["clip.mp4"])  # the good source is untouched
    assert len(by_source["clip.mp4"]) == 3
    stats = json.loads(runner.invoke(app, ["stats", str(out), "--json"]).output)
    assert stats["errors_by_reason"].get("source_unreadable", 0) >= 2


def test_pair_folder_with_mismatched_sizes(tmp_path):
    folder = write_image_pair_folder(tmp_path / "pairs", num_pairs=3, width=192, height=128, seed=1)
    right = folder / "right" / "pair_001.png"
    cv2.imwrite(str(right), cv2.resize(cv2.imread(str(right)), (190, 128)))
    out = tmp_path / "out"
    result = runner.invoke(app, ["curate", str(folder), "--out", str(out), "--min-consistent", "0"])
    assert result.exit_code == 0, result.output  # the source could be read; one frame could not
    rows = {r["frame_index"]: r for r in _rows(out)}
    assert rows[1]["status"] == "error" and rows[1]["reason"].startswith("size_mismatch")
    assert rows[0]["status"] != "error" and rows[2]["status"] != "error"


def test_calibration_missing_fields(clip, tmp_path):
    calib = tmp_path / "calib.json"
    calib.write_text(json.dumps({"K1": np.eye(3).tolist(), "image_size": [256, 160]}))
    out = tmp_path / "out"
    result = _curate(str(clip.video), "--out", str(out), "--calib", str(calib))
    assert result.exit_code == 1
    (row,) = _rows(out)
    assert row["status"] == "error" and row["reason_code"] == "calibration_invalid"
    assert "missing field(s)" in row["reason"] and "calib.json" in row["reason"]


def test_backend_returning_nan_and_missing_maps(clip, tmp_path):
    teacher = tmp_path / "teacher"
    teacher.mkdir()
    for i in (0, 2):
        np.save(teacher / f"clip_{i:06d}.npy", np.full((160, 256), 12.0, np.float32))
    np.save(teacher / "clip_004.npy", np.zeros(1))  # a stray file must not confuse lookup
    np.save(teacher / "clip_000004.npy", np.full((160, 256), np.nan, np.float32))
    out = tmp_path / "out"
    result = _curate(str(clip.video), "--out", str(out), "--fov-deg", "60", "--teacher", f"files:{teacher}",
                     "--mono", "none", "--sky", "none")
    assert result.exit_code == 0, result.output  # frame errors, not source errors
    rows = {r["frame_index"]: r for r in _rows(out)}
    assert rows[4]["status"] == "error" and rows[4]["reason_code"] == "teacher_no_output"
    assert rows[0]["status"] == "kept"
    # A mono folder lacking maps: error rows naming the key.
    empty = tmp_path / "mono"
    empty.mkdir()
    out2 = tmp_path / "out2"
    _curate(str(clip.video), "--out", str(out2), "--fov-deg", "60", "--mono", f"files:{empty}")
    reasons = [r["reason"] for r in _rows(out2) if r["status"] == "error"]
    assert reasons and all("no map for key 'clip_" in r for r in reasons)


def test_unusable_options_exit_2_and_write_nothing(clip, tmp_path):
    out = tmp_path / "out"
    for args, message in [
        (["--teacher", "files:/does/not/exist"], "does not exist"),
        (["--teacher", "raft"], "unknown backend 'raft'"),
        (["--sky", "heuristic:/x"], "takes no path"),
        (["--layout", "diagonal"], "unknown layout"),
        (["--stride", "0"], "--stride must be >= 1"),
    ]:
        result = _curate(str(clip.video), "--out", str(out), *args)
        assert result.exit_code == 2, (args, result.output)
        assert message in result.output, (args, result.output)
    assert not out.exists() or not any(out.iterdir())
    typo = runner.invoke(app, ["curate", str(clip.video), "--out", str(out), "--strid", "3"])
    assert typo.exit_code == 2 and "No such option" in typo.output


def test_other_options_on_existing_output_lose_nothing(clip, tmp_path):
    out = tmp_path / "out"
    assert _curate(str(clip.video), "--out", str(out), "--fov-deg", "60").exit_code == 0
    before = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in out.iterdir()}
    result = _curate(str(clip.video), "--out", str(out), "--fov-deg", "70")
    assert result.exit_code == 2 and "--overwrite" in result.output
    assert {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in out.iterdir()} == before
    (out / "notes.txt").write_text("mine")
    assert _curate(str(clip.video), "--out", str(out), "--fov-deg", "70", "--overwrite").exit_code == 0
    assert (out / "notes.txt").read_text() == "mine"  # --overwrite removes only this tool's files
