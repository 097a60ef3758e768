"""Trustworthy under misuse (issue 25 §2-§6): one run per output, corruption never laundered, every mistake one clear line, likely mistakes said."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from cli.main import app
from stereo_data_engine.output.storage import OutputLocation
from stereo_data_engine.synthetic import write_demo_clip, write_image_pair_folder

pytestmark = pytest.mark.slow  # curations and commands run the way users misuse them

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    return write_demo_clip(tmp_path_factory.mktemp("clip"), width=256, height=160, num_frames=6, seed=5,
                           duplicate_frames=(), blurred_frames=())


@pytest.fixture(scope="module")
def curated(clip, tmp_path_factory):
    """A finished run with --keep-rejected and a files: mono, curated once for the tests that damage a copy."""
    out = tmp_path_factory.mktemp("curated") / "out"
    result = runner.invoke(app, ["curate", str(clip.video), "--out", str(out), "--stride", "2", "--fov-deg", "60",
                                 "--mono", f"files:{clip.mono_dir}", "--mono-output", "inverse", "--keep-rejected"])
    assert result.exit_code == 0, result.output
    return out


def _one_line_error(result, code: int, *phrases: str) -> str:
    """The run failed with ``code`` and one ``error:`` line holding every phrase, no traceback."""
    text = result.output if hasattr(result, "output") else result.stderr
    assert result.exit_code == code if hasattr(result, "exit_code") else result.returncode == code, text
    assert "Traceback" not in text, text
    errors = [line for line in text.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, text
    for phrase in phrases:
        assert phrase in errors[0], errors[0]
    return errors[0]


def _digests(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir()) if p.is_file()}


def _curate(*args: str):
    return runner.invoke(app, ["curate", "--stride", "2", "--fov-deg", "60", "--mono", "none", *args])


def _sde(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cli.main", *args], cwd=ROOT, capture_output=True, text=True, **kw)


# --------------------------------------------------------------- §4 tracebacks become one line


def test_min_matches_0_is_refused_before_anything_is_written(clip, tmp_path):
    out = tmp_path / "out"
    _one_line_error(_curate(str(clip.video), "--out", str(out), "--min-matches", "0"), 2, "--min-matches must be >= 1")
    assert not out.exists() or not any(out.iterdir())
    assert _curate(str(clip.video), "--out", str(out)).exit_code == 0


def test_manifest_holding_only_a_header(tmp_path):
    manifest = tmp_path / "m.csv"
    manifest.write_text("source\n")
    _one_line_error(_curate(str(manifest), "--out", str(tmp_path / "out")), 2, "no sources to curate")


def test_out_that_is_a_file(clip, tmp_path):
    out = tmp_path / "afile"
    out.write_text("mine")
    _one_line_error(_curate(str(clip.video), "--out", str(out)), 2, "is a file, not a folder")
    _one_line_error(_curate(str(clip.video), "--out", str(out / "sub")), 2, "is a file")
    assert out.read_text() == "mine"


def test_stats_on_a_damaged_parquet(curated, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(curated, out)
    sidecar = out / "shard-000000.frames.parquet"
    data = bytearray(sidecar.read_bytes())
    data[len(data) // 2: len(data) // 2 + 64] = b"\x00" * 64
    sidecar.write_bytes(bytes(data[: len(data) - 40]))  # and its footer cut
    _one_line_error(runner.invoke(app, ["stats", str(out)]), 1, "shard-000000.frames.parquet")


@pytest.mark.parametrize("damage", ["stats", "parquet", "tar", "truncated tar"])
def test_refilter_of_a_damaged_output_is_one_line(curated, tmp_path, damage):
    src = tmp_path / "src"
    shutil.copytree(curated, src)
    name = {"stats": "shard-000000.stats.json", "parquet": "shard-000000.frames.parquet"}.get(damage, "shard-000000.tar")
    if damage == "truncated tar":
        data = (src / name).read_bytes()
        (src / name).write_bytes(data[: len(data) // 2])
    else:
        (src / name).unlink()
    result = runner.invoke(app, ["refilter", str(src), "--out", str(tmp_path / "dst"), "--min-consistent", "0.7"])
    _one_line_error(result, 1, name)
    assert not (tmp_path / "dst" / "index.json").exists()


def test_a_refused_first_attempt_does_not_block_the_corrected_run(clip, tmp_path):
    """A typo'd source (every frame an error row) or a run that wrote only its
    plan is replaced by the corrected command, not refused as "other options"."""
    out = tmp_path / "out"
    typo = tmp_path / "clpi.mp4"
    assert _curate(str(typo), "--out", str(out)).exit_code == 1  # one source_unreadable row
    fixed = _curate(str(clip.video), "--out", str(out))
    assert fixed.exit_code == 0, fixed.output
    rows = [r for p in out.glob("*.frames.parquet") for r in pq.read_table(p).to_pylist()]
    assert rows and all(r["source"] == str(clip.video) for r in rows)
    assert runner.invoke(app, ["validate", str(out)]).exit_code == 0


def test_a_refused_resume_names_what_differs_old_and_new(clip, tmp_path):
    out = tmp_path / "out"
    assert _curate(str(clip.video), "--out", str(out)).exit_code == 0
    before = _digests(out)
    line = _one_line_error(_curate(str(clip.video), "--out", str(out), "--fov-deg", "70", "--max-sky", "0.5"), 2,
                           "--fov-deg 60.0 (now 70.0)", "--max-sky 0.9 (now 0.5)", "--overwrite")
    assert "fingerprint" not in line
    other = tmp_path / "other.mp4"
    shutil.copy(clip.video, other)
    _one_line_error(_curate(str(other), "--out", str(out)), 2, f"{clip.video} removed", f"{other} added")
    assert _digests(out) == before


def test_utf8_bom_manifests_work(clip, tmp_path):
    csv_manifest = tmp_path / "excel.csv"
    csv_manifest.write_bytes(b"\xef\xbb\xbf" + f"source,name\n{clip.video},clip\n".encode())
    txt_manifest = tmp_path / "list.txt"
    txt_manifest.write_bytes(b"\xef\xbb\xbf" + f"{clip.video}\n".encode())
    for manifest in (csv_manifest, txt_manifest):
        out = tmp_path / f"out-{manifest.suffix[1:]}"
        result = _curate(str(manifest), "--out", str(out))
        assert result.exit_code == 0, result.output
        assert {r["status"] for p in out.glob("*.frames.parquet") for r in pq.read_table(p).to_pylist()} != {"error"}


def test_missing_txt_and_csv_manifests_are_treated_alike(tmp_path):
    for name in ("nope.txt", "nope.csv"):
        _one_line_error(_curate(str(tmp_path / name), "--out", str(tmp_path / "out")), 2, name, "manifest not found")
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_file_urls_work_for_every_command_that_takes_out(curated, tmp_path):
    url = f"file://{curated}"
    assert runner.invoke(app, ["stats", url, "--json"]).exit_code == 0
    assert runner.invoke(app, ["validate", url]).exit_code == 0
    key = pq.read_table(curated / "shard-000000.frames.parquet").to_pylist()[0]["key"]
    result = runner.invoke(app, ["inspect", url, key, "-o", str(tmp_path / "panel.png")])
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["report", url, "-o", str(tmp_path / "report.html")])
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["refilter", url, "--out", f"file://{tmp_path / 'dst'}", "--min-consistent", "0.7"])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "dst" / "index.json").exists()


# --------------------------------------------------------------- §2 one run per output


@pytest.mark.slow
def test_two_curations_on_one_out_one_refused_naming_the_holder(tmp_path):
    LOCK_NAME = ".sde.lock"
    longer = write_demo_clip(tmp_path / "clip", width=256, height=160, num_frames=40, seed=5,
                             duplicate_frames=(), blurred_frames=())
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "cli.main", "curate", str(longer.video), "--out", str(out), "--stride", "1",
           "--fov-deg", "60", "--mono", "none", "--samples-per-shard", "8"]
    first = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(0.4)
    second = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    results = [(p.wait(timeout=300), p.communicate()[1]) for p in (first, second)]
    codes = sorted(code for code, _ in results)
    assert codes == [0, 2], results
    refused = next(err for code, err in results if code == 2)
    assert "Traceback" not in refused
    line = next(x for x in refused.splitlines() if x.startswith("error:"))
    holder = first if results[0][0] == 0 else second
    assert f"pid {holder.pid}" in line and "on host" in line and "ps -p" in line, line
    assert runner.invoke(app, ["validate", str(out)]).exit_code == 0
    assert not (out / LOCK_NAME).exists()  # released


def test_overwrite_and_refilter_never_touch_an_out_held_by_a_run(curated, clip, tmp_path):
    from stereo_data_engine.output.out_lock import LOCK_NAME, OutputLock

    out = tmp_path / "out"
    shutil.copytree(curated, out)
    before = _digests(out)
    with OutputLock(OutputLocation(out), command="sde curate (a live run)"):
        _one_line_error(_curate(str(clip.video), "--out", str(out), "--overwrite"), 2, "in use by another sde run",
                        f"pid {os.getpid()}")
        result = runner.invoke(app, ["refilter", str(curated), "--out", str(out), "--overwrite",
                                     "--min-consistent", "0.7"])
        _one_line_error(result, 2, "in use by another sde run")
        assert {k: v for k, v in _digests(out).items() if k != LOCK_NAME} == before
    assert not (out / LOCK_NAME).exists()


def test_a_remote_lease_refuses_a_second_run_and_expires(monkeypatch):
    """The object-store lease (memory://: one process, the same store):
    held -> refused naming the holder and its expiry; not renewed -> taken over."""
    import stereo_data_engine.output.out_lock as out_lock
    from stereo_data_engine.output.out_lock import LOCK_NAME, OutputBusyError, OutputLock

    monkeypatch.setattr(out_lock, "SETTLE_S", 0.01)
    store = OutputLocation("memory://lease-test/out")
    first = OutputLock(store, command="sde curate A", lease_s=0.8).acquire()
    try:
        with pytest.raises(OutputBusyError, match=r"pid \d+ on host .*sde curate A.*expires at"):
            OutputLock(OutputLocation("memory://lease-test/out"), command="B", lease_s=0.8).acquire()
        time.sleep(0.5)  # renewed every 0.2 s: still held after longer than nothing would keep it
        with pytest.raises(OutputBusyError):
            OutputLock(OutputLocation("memory://lease-test/out"), command="B", lease_s=0.8).acquire()
    finally:
        first._stop.set()  # a holder that stalls: no more heartbeats
        first._thread.join()
    time.sleep(1.0)
    second = OutputLock(OutputLocation("memory://lease-test/out"), command="C", lease_s=0.8).acquire()
    assert json.loads(store.read_bytes(LOCK_NAME))["command"] == "C"
    second.release()
    assert LOCK_NAME not in OutputLocation("memory://lease-test/out").names(fresh=True)


# --------------------------------------------------------------- §3 refilter never launders corruption


def _overwrite_inside_member(tar: Path, suffix: str, nbytes: int = 64) -> str:
    """Overwrite ``nbytes`` in the middle of the first member ending in
    ``suffix`` (its data, not its header); returns the member's name."""
    import tarfile

    with tarfile.open(tar) as tf:
        member = next(m for m in tf.getmembers() if m.name.endswith(suffix))
    data = bytearray(tar.read_bytes())
    at = member.offset_data + member.size // 2
    data[at: at + nbytes] = np.random.default_rng(0).integers(0, 256, nbytes, dtype=np.uint8).tobytes()
    tar.write_bytes(bytes(data))
    return member.name


def test_validate_decode_catches_a_jpeg_libjpeg_only_warns_about(curated, tmp_path):
    import cv2

    out = tmp_path / "out"
    shutil.copytree(curated, out)
    name = _overwrite_inside_member(out / "shard-000000.tar", ".left.jpg")
    import tarfile

    with tarfile.open(out / "shard-000000.tar") as tf:
        damaged = tf.extractfile(name).read()
    assert cv2.imdecode(np.frombuffer(damaged, np.uint8), cv2.IMREAD_COLOR) is not None  # OpenCV: an image
    report = runner.invoke(app, ["validate", str(out), "--json"])
    assert report.exit_code == 1
    problems = json.loads(report.output)["problems"]
    key = name.split(".")[0]
    assert any(f"{key} left is a damaged JPEG" in p for p in problems), problems


def test_refilter_refuses_a_damaged_member_naming_it(curated, tmp_path):
    src = tmp_path / "src"
    shutil.copytree(curated, src)
    name = _overwrite_inside_member(src / "shard-000000.tar", ".left.jpg")
    dst = tmp_path / "dst"
    result = runner.invoke(app, ["refilter", str(src), "--out", str(dst), "--min-consistent", "0.7"])
    _one_line_error(result, 1, f"member {name} is damaged")
    assert not (dst / "index.json").exists() and not list(dst.glob("shard-000000.*"))


def test_refilter_refuses_a_tar_whose_sha256_changed(curated, tmp_path):
    """A byte changed where no decoder looks (a PNG member's tail padding is
    not checked by it, the tar's end blocks are): the recorded sha256 catches it."""
    src = tmp_path / "src"
    shutil.copytree(curated, src)
    tar = src / "rejected-000000.tar" if (src / "rejected-000000.tar").stat().st_size > 2048 else src / "shard-000000.tar"
    data = bytearray(tar.read_bytes())
    data[-100] ^= 0xFF  # inside the end-of-archive zero blocks
    tar.write_bytes(bytes(data))
    result = runner.invoke(app, ["refilter", str(src), "--out", str(tmp_path / "dst"), "--min-consistent", "0.7"])
    _one_line_error(result, 1, tar.name, "sha256", "not the one recorded")


# --------------------------------------------------------------- §5 likely mistakes said


def _eye_video(path: Path, frames: list[np.ndarray], fps: float = 10.0) -> Path:
    import cv2

    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    assert writer.isOpened()
    for f in frames:
        writer.write(f)
    writer.release()
    return path


def test_eye_files_of_different_lengths_warn_naming_both_counts(tmp_path):
    from conftest import textured_pair

    from stereo_data_engine.ingest.decode import EyeLengthWarning

    pairs = [textured_pair(96, 128, 8, seed=i) for i in range(9)]
    left = _eye_video(tmp_path / "left.avi", [p[0] for p in pairs])
    right = _eye_video(tmp_path / "right.avi", [p[1] for p in pairs[:6]])
    with pytest.warns(EyeLengthWarning) as caught:
        result = _curate(str(left), "--right", str(right), "--out", str(tmp_path / "out"), "--stride", "1")
    assert result.exit_code in (0, 1), result.output
    message = str(caught[0].message)
    assert "has 9 frames" in message and "right.avi" in message and "has 6" in message, message


@pytest.mark.slow
def test_ctrl_c_exits_130_and_says_rerunning_resumes(tmp_path):
    import signal

    longer = write_demo_clip(tmp_path / "clip", width=256, height=160, num_frames=120, seed=5,
                             duplicate_frames=(), blurred_frames=())
    cmd = [sys.executable, "-m", "cli.main", "curate", str(longer.video), "--out", str(tmp_path / "out"),
           "--stride", "1", "--fov-deg", "60", "--mono", "none", "--samples-per-shard", "8"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # its own group: Ctrl-C in a terminal signals the whole group
    # Ctrl-C once the first shard is finished, with 14 to go: never before the run works, never after it ends
    # (a fixed sleep was both, on a busy and on a quiet machine).
    deadline = time.monotonic() + 90
    while not (tmp_path / "out" / "shard-000000.stats.json").exists() and proc.poll() is None:
        assert time.monotonic() < deadline, "the run wrote no shard in 90 s"
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert "re-running the same command resumes" in err, err
    again = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    assert again.returncode == 0, again.stderr


def test_decoder_chatter_does_not_reach_stderr(tmp_path):
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"\x00not a video\x00" * 500)
    result = _sde("curate", str(junk), "--out", str(tmp_path / "out"), "--mono", "none")
    assert result.returncode == 1
    assert "moov atom" not in result.stderr and "[ WARN" not in result.stderr, result.stderr
    assert "cannot open as video" in result.stderr  # the real error stays, as the source's error row


def test_inspect_of_a_frame_not_stored_says_keep_rejected_would_show_it(clip, tmp_path):
    out = tmp_path / "out"
    assert runner.invoke(app, ["curate", str(clip.video), "--out", str(out), "--stride", "2", "--fov-deg", "60",
                               "--mono", f"files:{clip.mono_dir}", "--mono-output", "inverse",
                               "--min-consistent", "0.99"]).exit_code == 0
    rows = [r for p in out.glob("*.frames.parquet") for r in pq.read_table(p).to_pylist()]
    row = next(r for r in rows if r["reason_code"] == "low_consistency")
    result = runner.invoke(app, ["inspect", str(out), row["key"], "-o", str(tmp_path / "panel.png")])
    assert result.exit_code == 0, result.output
    assert "--keep-rejected" in result.output and "not stored" in result.output, result.output


# --------------------------------------------------------------- §6 inspect of a files: mono run


def test_inspect_draws_frames_of_an_image_folder_curated_with_a_files_mono(tmp_path, caplog):
    folder = write_image_pair_folder(tmp_path / "pairs", num_pairs=3, width=192, height=128, seed=1)
    out = tmp_path / "out"
    result = runner.invoke(app, ["curate", str(folder), "--out", str(out), "--fov-deg", "60",
                                 "--mono", f"files:{folder / 'gt'}", "--mono-output", "inverse",
                                 "--min-consistent", "0", "--min-frame-change", "0"])
    assert result.exit_code == 0, result.output
    rows = [r for p in out.glob("*.frames.parquet") for r in pq.read_table(p).to_pylist()]
    stored = [r for r in rows if r["status"] == "kept"]
    assert stored and all(r["mono_fit_scale"] is not None for r in stored)
    for r in stored:
        with caplog.at_level("WARNING", logger="stereo_data_engine.inspect.panel"):
            result = runner.invoke(app, ["inspect", str(out), r["key"], "-o", str(tmp_path / f"{r['key']}.png")])
        assert result.exit_code == 0, result.output
        assert "cannot be re-read" not in caplog.text  # the maps were found by file stem, as curation found them


# --------------------------------------------------------------- §2 a local OUT on a multi-node Ray cluster


@pytest.mark.slow
def test_ray_nodes_that_do_not_share_a_local_out_exit_2(clip, tmp_path):
    """Two Ray nodes on this machine, each started in its own folder, and an
    OUT of ``/proc/self/cwd/out``: each process resolves it to its own
    working directory, so every node writes to a folder of its own -- as
    nodes with their own disks do. The run stops before its first shard."""
    import signal
    import socket

    pytest.importorskip("ray")
    ray_bin = Path(sys.executable).with_name("ray")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    head_dir, node_dir = tmp_path / "head", tmp_path / "node"
    head_dir.mkdir()
    node_dir.mkdir()
    env = dict(os.environ, PYTHONPATH=str(ROOT), RAY_USAGE_STATS_ENABLED="0")
    common = ["--num-cpus", "1", "--block", "--disable-usage-stats"]
    # A temporary directory of its own (short: Ray's socket paths must fit 107 bytes), so that this
    # cluster's address file never becomes the one a plain ray.init() elsewhere would join.
    ray_tmp = tempfile.mkdtemp(prefix="sde-ray-", dir="/tmp")
    procs = [subprocess.Popen([str(ray_bin), "start", "--head", "--node-ip-address", "127.0.0.1", "--port", str(port),
                               "--include-dashboard", "false", "--temp-dir", ray_tmp, *common], cwd=head_dir, env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)]
    try:
        address = f"127.0.0.1:{port}"
        time.sleep(8)
        procs.append(subprocess.Popen([str(ray_bin), "start", "--address", address, "--node-ip-address", "127.0.0.1",
                                       "--resources", '{"second": 1}', *common], cwd=node_dir, env=env,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True))
        import ray

        deadline = time.monotonic() + 60
        ray.init(address=address, log_to_driver=False)
        try:
            while len([n for n in ray.nodes() if n["Alive"]]) < 2 and time.monotonic() < deadline:
                time.sleep(1)
            assert len([n for n in ray.nodes() if n["Alive"]]) == 2
        finally:
            ray.shutdown()
        result = subprocess.run([sys.executable, "-m", "cli.main", "curate", str(clip.video), "--out",
                                 "/proc/self/cwd/out", "--stride", "2", "--fov-deg", "60", "--mono", "none",
                                 "--executor", "ray", "--ray-address", address],
                                cwd=head_dir, env=env, capture_output=True, text=True, timeout=240)
        assert result.returncode == 2, result.stderr
        line = next(x for x in result.stderr.splitlines() if x.startswith("error:"))
        assert "not the same folder on every Ray node" in line and "--out s3://" in line and "shared" in line, line
        assert not list((head_dir / "out").glob("shard-*")) and not list((node_dir / "out").glob("shard-*"))
        assert not list((node_dir / "out").glob(".sde-probe-*"))  # the node's probe removed too
    finally:
        for p in procs[::-1]:
            try:
                os.killpg(p.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        for p in procs[::-1]:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
        shutil.rmtree(ray_tmp, ignore_errors=True)


def test_the_concealed_last_frame_of_a_cut_video_is_dropped(tmp_path):
    """An AVI cut in the middle of its last frame: OpenCV decodes that frame
    (its missing half concealed) as if whole; FFmpeg, asked through PyAV,
    says it is damaged, and it becomes a ``damaged_frame`` error row."""
    av = pytest.importorskip("av")
    from conftest import textured_pair, write_sbs_video

    frames = []
    for i in range(6):
        left, right = textured_pair(96, 200, 8, seed=1)
        frames.append((np.ascontiguousarray(left[:, i * 3: i * 3 + 128]), np.ascontiguousarray(right[:, i * 3: i * 3 + 128])))
    whole = write_sbs_video(tmp_path / "whole.avi", frames)
    with av.open(str(whole)) as container:
        pos, size = [(p.pos, p.size) for p in container.demux(video=0) if p.size][-1]
    cut = tmp_path / "cut.avi"
    cut.write_bytes(whole.read_bytes()[: pos + size // 2])
    for video, damaged in ((whole, False), (cut, True)):
        out = tmp_path / f"out-{video.stem}"
        result = _curate(str(video), "--out", str(out), "--stride", "1", "--min-frame-change", "0")
        rows = {r["frame_index"]: r for p in out.glob("*.frames.parquet") for r in pq.read_table(p).to_pylist()}
        assert sorted(rows) == list(range(6)), result.output
        assert all(rows[i]["status"] != "error" for i in range(5)), result.output
        if damaged:
            assert result.exit_code == 1
            assert rows[5]["status"] == "error" and rows[5]["reason_code"] == "damaged_frame", rows[5]
            assert "frame 5" in rows[5]["reason"] and "cut.avi" in rows[5]["reason"]
        else:
            assert result.exit_code == 0 and rows[5]["status"] != "error", result.output
