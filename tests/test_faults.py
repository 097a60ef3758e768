"""Faults injected for real into the local executor: a worker killed with
SIGKILL, a source that blocks the decoder past the unit timeout, an output
whose files may not grow. After each: nothing partial under a final name,
no frame twice, no frame lost, and `sde validate` agrees."""

from __future__ import annotations

import json
import os
import re
import resource
import signal
import subprocess
import sys
import tarfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from crash_hook import frame_rows, mark_crash, worker_pids, write_crash_hook
from conftest import demo_clip_config, output_digests

from stereo_data_engine.config import CurateConfig
from stereo_data_engine.run.executor import run_curation
from stereo_data_engine.ingest.sources import resolve_sources
from stereo_data_engine.synthetic import write_demo_clip, write_image_pair_folder
from stereo_data_engine.run.unit_runner import worker_device
from stereo_data_engine.inspect.validate import validate_output

pytestmark = pytest.mark.slow  # curations with real crashes, hangs and full disks

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    # 12 frames, 4 per shard -> 3 shards.
    return write_demo_clip(tmp_path_factory.mktemp("clip"), width=256, height=160, num_frames=12, seed=7,
                           duplicate_frames=(), blurred_frames=())


def _curate(clip, out, **kw):
    return run_curation(list(resolve_sources([str(clip.video)])), demo_clip_config(clip, **kw), out)


def _tar_differences(out: Path, reference: Path) -> str:
    """Which members of which tars differ from the reference, and whether a
    differing PNG's pixels differ too (bytes only: the encoder; pixels: the
    labels): the message of a failed identity check."""
    lines = []
    for ref_tar in sorted(reference.glob("*.tar")):
        def members(path: Path) -> dict[str, bytes]:
            if not path.exists():
                return {}
            with tarfile.open(path) as tar:
                return {m.name: tar.extractfile(m).read() for m in tar.getmembers()}
        got, want = members(out / ref_tar.name), members(ref_tar)
        for name in sorted(set(got) | set(want)):
            if got.get(name) == want.get(name):
                continue
            note = "missing" if name not in got else "extra" if name not in want else "bytes differ"
            if note == "bytes differ" and name.endswith(".png"):
                a, b = (cv2.imdecode(np.frombuffer(x, np.uint8), cv2.IMREAD_UNCHANGED) for x in (got[name], want[name]))
                note += f", {int(np.count_nonzero(a != b))} pixel values differ" if a.shape == b.shape else ", shapes differ"
            elif note == "bytes differ" and name.endswith(".json"):
                note += f": {got[name][:400]!r} vs {want[name][:400]!r}"
            lines.append(f"{ref_tar.name}/{name}: {note}")
    return "\n".join(lines) or "tars equal (index.json differs)"


def _rows(path: Path) -> list[dict]:
    return pq.read_table(path).to_pylist()


@pytest.fixture(scope="module")
def reference(clip, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref")
    summary = _curate(clip, out)
    assert summary.exit_code == 0 and summary.shards_total == 3 and summary.frames_kept > 0
    return out


class Killer(threading.Thread):
    """Kills the worker (SIGKILL) each time ``trigger`` appears, up to ``times``."""

    def __init__(self, trigger: Path, times: int):
        super().__init__(daemon=True)
        self.trigger, self.times, self.killed, self.stop = trigger, times, [], threading.Event()

    def run(self) -> None:
        deadline = time.monotonic() + 90
        while len(self.killed) < self.times and not self.stop.is_set() and time.monotonic() < deadline:
            if self.trigger.exists():
                pids = [p for p in worker_pids() if p not in self.killed]
                if len(pids) == 1:
                    os.kill(pids[0], signal.SIGKILL)
                    self.killed.append(pids[0])
                    while self.trigger.exists() and not self.stop.is_set():  # until the driver cleans up
                        time.sleep(0.002)
            time.sleep(0.002)


def test_worker_killed_mid_shard_is_retried_to_identical_output(clip, reference, tmp_path):
    out = tmp_path / "out"
    killer = Killer(out / "shard-000001.tar.tmp", times=1)
    killer.start()
    try:
        summary = _curate(clip, out, workers=1)
    finally:
        killer.stop.set()
        killer.join()
    assert len(killer.killed) == 1, "the fault was not injected"
    assert not Path(f"/proc/{killer.killed[0]}").exists()
    assert summary.exit_code == 0 and summary.retries == 1 and summary.failed_shards == ()
    assert output_digests(out) == output_digests(reference), _tar_differences(out, reference)
    assert not list(out.glob("*.tmp"))
    report = validate_output(out)
    assert report["ok"], report["problems"]


def test_shard_that_always_kills_its_worker_is_recorded_then_retried_alone(clip, reference, crash_hook, tmp_path,
                                                                          monkeypatch):
    """Killed while its files are finished (every frame written, none in
    flight): no frame can be blamed, so the shard fails as a whole. The
    worker dies for real (SIGKILL) just before its done marker lands, on every
    attempt (the crash hook's rename trigger: no polling race)."""
    out = tmp_path / "out"
    monkeypatch.setenv("SDE_TEST_KILL_ON_REPLACE", "shard-000001.stats.json")
    summary = _curate(clip, out, workers=1, max_retries=1)
    monkeypatch.delenv("SDE_TEST_KILL_ON_REPLACE")
    assert summary.failed_shards == (1,) and summary.exit_code == 1
    rows = _rows(out / "shard-000001.frames.parquet")
    assert [r["frame_index"] for r in rows] == [4, 5, 6, 7]  # every planned frame, once
    assert {r["status"] for r in rows} == {"error"}
    assert {r["reason"] for r in rows} == {"unit_failed: worker died (signal SIGKILL) after 2 attempts"}
    assert tarfile.open(out / "shard-000001.tar").getmembers() == []
    stats = json.loads((out / "shard-000001.stats.json").read_text())
    assert stats["failed"] is True and stats["frames_error"] == 4
    index = json.loads((out / "index.json").read_text())
    assert index["failed_shards"] == [1] and index["num_frames"] == 12
    report = validate_output(out)
    assert report["ok"], report["problems"]  # index, parquet and tar agree, failed shard included

    # The re-run retries only the failed shard and ends as an undisturbed run.
    untouched = {n: os.stat(out / n).st_ino for n in ("shard-000000.tar", "shard-000002.tar")}
    again = _curate(clip, out, workers=1)
    assert again.resumed and again.shards_run == 1 and again.exit_code == 0
    assert {n: os.stat(out / n).st_ino for n in untouched} == untouched
    assert output_digests(out) == output_digests(reference), _tar_differences(out, reference)
    assert validate_output(out)["ok"]


def _blocks_reading(fifo: Path) -> bool:
    """Check the injected fault for real: cv2.imread on the FIFO blocks."""
    t = threading.Thread(target=cv2.imread, args=(str(fifo),), daemon=True)
    t.start()
    t.join(0.5)
    blocked = t.is_alive()
    fd = os.open(fifo, os.O_WRONLY | os.O_NONBLOCK)  # a writer that closes at once: the reader sees EOF
    os.close(fd)
    t.join(5)
    return blocked


def test_hanging_source_times_out_and_is_recorded(tmp_path):
    folder = write_image_pair_folder(tmp_path / "pairs", num_pairs=6, width=192, height=128, seed=2)
    good = (folder / "left" / "pair_003.png").read_bytes()
    (folder / "left" / "pair_003.png").unlink()
    os.mkfifo(folder / "left" / "pair_003.png")  # no writer ever: open() blocks inside the decoder
    assert _blocks_reading(folder / "left" / "pair_003.png")
    cfg = CurateConfig(mono="none", samples_per_shard=2, unit_timeout_s=4, max_retries=1, workers=2)
    out = tmp_path / "out"
    specs = list(resolve_sources([str(folder)]))
    t0 = time.monotonic()
    summary = run_curation(specs, cfg, out)
    assert time.monotonic() - t0 < 60
    assert summary.failed_shards == (1,) and summary.exit_code == 1 and summary.retries == 1
    rows = _rows(out / "shard-000001.frames.parquet")
    assert [(r["frame_index"], r["reason"]) for r in rows] == [
        (2, "unit_failed: timed out (4 s limit) after 2 attempts"),
        (3, "unit_failed: timed out (4 s limit) after 2 attempts"),
    ]
    for sid in (0, 2):  # the other shards finished normally
        assert {r["status"] for r in _rows(out / f"shard-00000{sid}.frames.parquet")} <= {"kept", "rejected"}
    assert validate_output(out)["ok"]
    from stereo_data_engine.inspect.stats import summarize

    assert summarize(out)["errors_by_reason"] == {"unit_failed": 2}

    # The input is fixed; the same command retries only that shard.
    (folder / "left" / "pair_003.png").unlink()
    (folder / "left" / "pair_003.png").write_bytes(good)
    again = run_curation(specs, cfg, out)
    assert again.shards_run == 1 and again.exit_code == 0
    assert [r["frame_index"] for r in _rows(out / "shard-000001.frames.parquet")] == [2, 3]
    assert summarize(out)["frames_error"] == 0
    assert validate_output(out)["ok"]


def _limit_file_size(limit: int):
    def apply() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))  # inherited by the workers
    return apply


def test_output_that_cannot_grow_stops_the_run_cleanly_then_resumes(clip, reference, tmp_path):
    """RLIMIT_FSIZE makes every write past 64 KiB fail with EFBIG (Python
    ignores SIGXFSZ), as a full disk fails with ENOSPC: the first shard tar
    cannot be written."""
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "cli.main", "curate", "--mono", "none", str(clip.video), "--out", str(out), "--stride", "1",
           "--fov-deg", str(clip.rig.fov_deg), "--samples-per-shard", "4", "--workers", "2"]
    full = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120,
                          preexec_fn=_limit_file_size(64 * 1024))
    assert full.returncode != 0
    assert "output full" in full.stderr and "re-run the same command" in full.stderr, full.stderr[-2000:]
    assert sorted(p.name for p in out.iterdir()) == ["plan.json"]  # nothing partial, nothing temporary
    again = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert again.returncode == 0, again.stderr[-2000:]
    assert output_digests(out) == output_digests(reference), _tar_differences(out, reference)
    assert validate_output(out)["ok"]


def test_full_tmpfs_gives_enospc_and_the_same_clean_stop(clip, reference, tmp_path):
    """A real 128 KiB tmpfs (needs mount privileges; skipped without them)."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=128k", "tmpfs", str(mnt)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here")
    try:
        from stereo_data_engine.run.run_state import OutputFullError

        out = mnt / "out"
        with pytest.raises(OutputFullError, match=r"No space left on device \(errno 28\)"):
            _curate(clip, out, workers=1)
        names = {p.name for p in out.iterdir()}
        partial = [n for n in names if n.startswith("shard-") and f"{n[:12]}.stats.json" not in names]
        assert not partial and not [n for n in names if n.endswith(".tmp")], names
        done = sorted(p.name for p in out.glob("*.stats.json"))
        subprocess.run(["cp", "-a", str(out), str(tmp_path / "moved")], check=True)
    finally:
        subprocess.run(["umount", str(mnt)], check=False)
    moved = tmp_path / "moved"
    assert sorted(p.name for p in moved.glob("*.stats.json")) == done
    summary = _curate(clip, moved, workers=1)
    assert summary.exit_code == 0 and summary.shards_run == 3 - len(done)
    assert output_digests(moved) == output_digests(reference)
    assert validate_output(moved)["ok"]


def test_sgbm_workers_never_import_torch(clip, tmp_path):
    code = (
        "import sys; from stereo_data_engine.config import CurateConfig; "
        "from stereo_data_engine.run.unit_runner import UnitRunner; from stereo_data_engine.ingest.plan import make_plan; "
        "from stereo_data_engine.ingest.sources import resolve_sources; "
        f"cfg = CurateConfig(stride=1, samples_per_shard=4, mono='none'); specs = list(resolve_sources([{str(clip.video)!r}])); "
        f"r = UnitRunner(cfg, {str(tmp_path)!r}, 1); r.run(make_plan(specs, cfg).for_shard(0)); print('torch' in sys.modules)"
    )
    result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip() == "False"


def test_one_gpu_per_worker_when_several():
    assert worker_device("auto", 0, 4) == "cuda:0" and worker_device("cuda", 5, 4) == "cuda:1"
    assert worker_device("auto", 3, 1) == "auto"  # one GPU: every worker uses it
    assert worker_device("cpu", 3, 4) == "cpu" and worker_device("cuda:2", 3, 4) == "cuda:2"


def test_a_worker_that_cannot_load_its_backends_stops_the_run_with_that_error(clip, tmp_path):
    """Not a fault to retry: the backend's own error reaches the caller (and
    the CLI's handling of it), no shard is written."""
    import shutil

    from stereo_data_engine.label.backends import BackendConfigError

    maps = tmp_path / "maps"
    maps.mkdir()
    out = tmp_path / "out"
    with pytest.raises(BackendConfigError, match="does not exist"):
        # The folder exists when the SPEC is checked and is gone when the worker loads it.
        run_curation(list(resolve_sources([str(clip.video)])), demo_clip_config(clip, teacher=f"files:{maps}"), out,
                     on_plan=lambda plan, todo: shutil.rmtree(maps))
    assert sorted(p.name for p in out.iterdir()) == ["plan.json"]


# ------------------------------------------------------------ hostile inputs
HOSTILE_NAMES = ["../../x", "a.b.c", "a-b-c", "x/y/../z", "ünï cødé", "n" * 300, "..", ".hidden", "/etc/passwd"]


def test_hostile_source_names_cannot_escape_out_or_forge_members(tmp_path):
    from stereo_data_engine.inspect.validate import MEMBER_RE

    rows = ["source,name"]
    for i, name in enumerate(HOSTILE_NAMES):
        folder = write_image_pair_folder(tmp_path / "in" / f"s{i}", num_pairs=1, width=128, height=96, seed=i)
        rows.append(f'{folder},"{name}"')
    manifest = tmp_path / "in" / "list.csv"
    manifest.write_text("\n".join(rows) + "\n", encoding="utf-8")
    before = sorted(p.name for p in tmp_path.iterdir())
    out = tmp_path / "out"
    summary = run_curation(list(resolve_sources([str(manifest)])), CurateConfig(mono="none", min_valid=0.0), out)
    assert summary.exit_code == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(before + ["out"])  # nothing written beside OUT
    assert all(p.is_file() and p.parent == out for p in out.rglob("*"))  # no sub-folders in OUT either
    keys = [r["key"] for p in sorted(out.glob("*.frames.parquet")) for r in _rows(p)]
    assert len(keys) == len(set(keys)) == len(HOSTILE_NAMES)  # no key forged onto another source's
    for key in keys:
        assert re.fullmatch(r"[A-Za-z0-9-]+_[0-9]{6}", key) and len(key) <= 64 + 7, key
    members = [m for p in sorted(out.glob("*.tar")) for m in tarfile.open(p).getmembers()]
    assert members and all(MEMBER_RE.match(m.name) and m.isfile() for m in members)
    assert validate_output(out)["ok"]


class _Bomb:
    """Unpickling this creates a marker file: proof that something unpickled."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def test_hostile_shard_members_are_reported_never_extracted_or_unpickled(clip, reference, tmp_path):
    import io
    import pickle
    import shutil

    from typer.testing import CliRunner

    from cli.main import app

    out = tmp_path / "out"
    shutil.copytree(reference, out)
    marker = tmp_path / "UNPICKLED"
    kept = next(r["key"] for r in _rows(out / "shard-000001.frames.parquet") if r["status"] == "kept")
    bomb = pickle.dumps(_Bomb(marker))
    with tarfile.open(out / "shard-000001.tar", "a") as tf:
        for name, payload in (("../evil.json", b"{}"), (f"{kept}.model.pth", bomb), ("/tmp/abs.json", b"{}"),
                              (f"{kept}.weights.pkl", bomb)):
            info = tarfile.TarInfo(name)
            info.size = len(payload)
            tf.addfile(info, io.BytesIO(payload))
        link = tarfile.TarInfo(f"{kept}.link.json")
        link.type, link.linkname = tarfile.SYMTYPE, "/etc/passwd"
        tf.addfile(link)
    runner = CliRunner()
    result = runner.invoke(app, ["validate", str(out)])
    assert result.exit_code == 1
    for bad in ("'../evil.json'", f"{kept}.model.pth", "'/tmp/abs.json'", f"{kept}.weights.pkl", f"{kept}.link.json"):
        assert bad in result.output, bad
    panel = tmp_path / "panel.png"
    shown = runner.invoke(app, ["inspect", str(out), kept, "-o", str(panel)])
    assert shown.exit_code == 0, shown.output  # the real members still draw; the others are only bytes
    hostile = runner.invoke(app, ["inspect", str(out), "../evil", "-o", str(panel)])
    assert hostile.exit_code == 1 and "not a sample key" in hostile.output
    assert not marker.exists()
    assert not (reference.parent / "evil.json").exists() and not (out.parent / "evil.json").exists()
    assert not Path("/tmp/abs.json").exists()


def test_no_reader_in_the_project_unpickles():
    """Source scan: no pickle/marshal loads, torch.load only with
    weights_only=True, numpy loads never allow pickles, YAML only safe. One load is
    allowed by design: ``sde teacher export-foundation`` unpickles the user's own
    FoundationStereo checkpoint when the safe reader refuses it (said in its help and log)."""
    allowed = {("train/foundation_teacher.py", 'torch.load(ckpt, map_location="cpu", weights_only=False)')}
    seen = set()
    bad = []
    patterns = [r"\bpickle\.loads?\(", r"\bmarshal\.loads?\(", r"\bdill\.", r"allow_pickle\s*=\s*True",
                r"yaml\.load\((?![^)]*SafeLoader)", r"\bjoblib\.load\("]
    for folder in ("stereo_data_engine", "train", "cli"):
        for path in (ROOT / folder).rglob("*.py"):
            text = path.read_text(encoding="utf-8")
            for pat in patterns:
                bad += [f"{path.relative_to(ROOT)}: {m.group(0)}" for m in re.finditer(pat, text)]
            for m in re.finditer(r"torch\.load\(([^)]*)\)", text):
                found = (path.relative_to(ROOT).as_posix(), m.group(0))
                if found in allowed and found not in seen:
                    seen.add(found)
                elif "weights_only=True" not in m.group(1):
                    bad.append(f"{path.relative_to(ROOT)}: {m.group(0)}")
    assert not bad, bad
    assert seen == allowed, "the allowed unpickling load moved: update this test"


# ------------------------------------------------ a frame that crashes its worker
@pytest.fixture
def crash_hook(tmp_path, monkeypatch):
    """The workers started by this test load the crash hook (tests/crash_hook.py)."""
    hook = write_crash_hook(tmp_path / "hook")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(p for p in (str(hook), os.environ.get("PYTHONPATH")) if p))
    return hook


def test_a_frame_that_crashes_its_decoder_is_skipped_and_the_shard_curated(crash_hook, tmp_path):
    """A real native crash while decoding one frame (SIGSEGV in shard 0,
    abort() in shard 1): the first death makes the shard run serially, the
    second pins the frame, which becomes a ``decoder_crash`` error row; every
    other frame is curated exactly as without the bad file."""
    folder = write_image_pair_folder(tmp_path / "pairs", num_pairs=6, width=192, height=128, seed=5)
    cfg = CurateConfig(mono="none", samples_per_shard=3, workers=1)
    specs = list(resolve_sources([str(folder)]))
    ref = run_curation(specs, cfg, tmp_path / "ref")
    assert ref.exit_code == 0 and ref.frames_kept > 0
    mark_crash(folder / "left" / "pair_001.png", "SEGV")
    mark_crash(folder / "right" / "pair_004.png", "ABRT")
    events = []
    out = tmp_path / "out"
    summary = run_curation(specs, cfg, out, on_frame=lambda event, tally: events.append((event, tally.as_dict())))
    assert summary.failed_shards == () and summary.retries == 4  # per shard: pipelined death, serial death
    assert summary.exit_code == 1 and summary.errors_by_reason == {"decoder_crash": 2}
    rows, expected = frame_rows(out), frame_rows(tmp_path / "ref")
    assert rows[1]["reason_code"] == rows[4]["reason_code"] == "decoder_crash"
    assert "SIGSEGV" in rows[1]["reason"] and "SIGABRT" in rows[4]["reason"]
    for i in (0, 2, 3, 5):
        assert (rows[i]["key"], rows[i]["status"], rows[i]["reason"]) == (
            expected[i]["key"], expected[i]["status"], expected[i]["reason"])
    kept = {r["key"] for r in rows.values() if r["status"] == "kept"}
    members = {m.name.split(".")[0] for p in sorted(out.glob("*.tar")) for m in tarfile.open(p).getmembers()}
    assert members == kept == {r["key"] for i, r in expected.items() if r["status"] == "kept" and i not in (1, 4)}
    report = validate_output(out)
    assert report["ok"], report["problems"]
    # Per-frame progress reached the driver: every frame's stages, and the run's tally at the end.
    stages = [e.stage for e, _ in events if e.key == "pairs_000000"]
    assert stages[-5:] == ["decode", "prepare", "models", "finish", "written"]  # its last (complete) attempt
    done = [t for e, t in events if e.stage == "written"][-1]
    assert done["planned"] == 6 and done["done"] == 6 and done["error"] == 2 and done["kept"] == len(kept)
    assert json.loads((out / "shard-000000.stats.json").read_text())["errors_by_reason"] == {"decoder_crash": 1}


def test_a_frame_that_kills_its_worker_in_a_model_stage_is_a_worker_crash(crash_hook, tmp_path):
    """The teacher (``files:``) reading one frame's map kills the worker
    (SIGKILL) on every attempt: that frame is a ``worker_crash`` row naming
    the stage; a single random kill elsewhere never convicts a frame (see
    test_worker_killed_mid_shard_is_retried_to_identical_output)."""
    folder = write_image_pair_folder(tmp_path / "pairs", num_pairs=4, width=192, height=128, seed=6)
    mark_crash(folder / "gt" / "pair_002.npy", "KILL")
    cfg = CurateConfig(mono="none", samples_per_shard=4, workers=1, teacher=f"files:{folder / 'gt'}")
    out = tmp_path / "out"
    summary = run_curation(list(resolve_sources([str(folder)])), cfg, out)
    rows = frame_rows(out)
    assert summary.failed_shards == () and summary.exit_code == 1
    assert rows[2]["reason_code"] == "worker_crash"
    assert "SIGKILL" in rows[2]["reason"] and "models stage" in rows[2]["reason"]
    assert all(rows[i]["status"] != "error" for i in (0, 1, 3)), [rows[i]["reason"] for i in (0, 1, 3)]
    assert validate_output(out)["ok"]


def test_a_run_with_an_error_row_exits_1_and_names_the_reasons(tmp_path):
    """One unreadable image among good pairs: the run finishes, exits 1, and
    both the console and --json summaries give kept/rejected/error counts
    and the error reasons with their counts (those of `sde stats`)."""
    from typer.testing import CliRunner

    from cli.main import app
    from stereo_data_engine.inspect.stats import summarize

    folder = write_image_pair_folder(tmp_path / "pairs", num_pairs=4, width=192, height=128, seed=8)
    (folder / "left" / "pair_002.png").write_bytes(b"not an image at all")
    runner = CliRunner()
    out = tmp_path / "out"
    shown = runner.invoke(app, ["curate", "--mono", "none", str(folder), "--out", str(out)])
    assert shown.exit_code == 1, shown.output
    s = summarize(out)
    assert s["frames_error"] == 1 and sum(s["errors_by_reason"].values()) == 1
    (code,) = s["errors_by_reason"]
    text = " ".join(shown.output.split())
    assert f"errors by reason: {code} 1" in text
    assert f"{s['frames_kept']} of 4 frames kept, {s['frames_rejected']} rejected, 1 error(s)" in text
    as_json = runner.invoke(app, ["curate", "--mono", "none", str(folder), "--out", str(out), "--json"])  # resumes: nothing to redo
    assert as_json.exit_code == 1
    result = json.loads(as_json.stdout)
    assert result["errors_by_reason"] == {code: 1} and result["frames_error"] == 1 and result["exit_code"] == 1
    assert result["frames_kept"] == s["frames_kept"] and result["frames_rejected"] == s["frames_rejected"]
    assert result["shards_run"] == 0 and result["failed_shards"] == []


def _constant_teacher(path: Path, disparity: float) -> Path:
    """A real ONNX stereo teacher (onnx.helper, no torch): disparity is
    ``disparity`` everywhere, [B, 1, H, W] from two [B, 3, H, W] inputs."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    image = lambda name: helper.make_tensor_value_info(name, TensorProto.FLOAT, ["b", 3, "h", "w"])  # noqa: E731
    nodes = [
        helper.make_node("ReduceMean", ["left"], ["mean"], axes=[1], keepdims=1),
        helper.make_node("Mul", ["mean", "zero"], ["flat"]),
        helper.make_node("Add", ["flat", "value"], ["disp"]),
    ]
    graph = helper.make_graph(
        nodes, "constant_teacher", [image("left"), image("right")],
        [helper.make_tensor_value_info("disp", TensorProto.FLOAT, ["b", 1, "h", "w"])],
        initializer=[helper.make_tensor("zero", TensorProto.FLOAT, [], [0.0]),
                     helper.make_tensor("value", TensorProto.FLOAT, [], [disparity])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))
    return path


def test_resume_refuses_a_model_file_that_changed_content_at_the_same_path(clip, tmp_path):
    """Same SPEC, same path, other weights: finished shards were labelled by
    the old model, so finishing the run with the new one is refused (exit 2)
    with a message naming the file; the finished shards stay as they were."""
    pytest.importorskip("onnxruntime")
    from typer.testing import CliRunner

    from cli.main import app
    from stereo_data_engine.ingest.plan import PlanMismatchError

    model = _constant_teacher(tmp_path / "teacher.onnx", 12.0)
    cfg = demo_clip_config(clip, teacher=f"onnx:{model}", sky="none", min_valid=0.0, workers=1, device="cpu")
    out = tmp_path / "out"
    specs = list(resolve_sources([str(clip.video)]))
    assert run_curation(specs, cfg, out).shards_run == 3
    (out / "shard-000002.stats.json").unlink()  # as if the run had been interrupted there
    finished = ("shard-000000", "shard-000001")
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir() if p.name.startswith(finished)}
    before["plan.json"] = (out / "plan.json").stat().st_mtime_ns

    _constant_teacher(model, 13.0)  # retrained in place
    with pytest.raises(PlanMismatchError, match=re.escape(f"the teacher model {model.resolve()} changed content")):
        run_curation(specs, cfg, out)
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir() if p.name in before} == before
    args = ["curate", "--mono", "none", str(clip.video), "--out", str(out), "--stride", "1", "--fov-deg", str(clip.rig.fov_deg),
            "--samples-per-shard", "4", "--min-valid", "0", "--teacher", f"onnx:{model}",
            "--sky", "none", "--device", "cpu"]
    refused = CliRunner().invoke(app, args)
    assert refused.exit_code == 2 and "changed content" in refused.output and "teacher.onnx" in refused.output

    _constant_teacher(model, 12.0)  # the same bytes again: the run resumes and finishes
    again = run_curation(specs, cfg, out)
    assert again.resumed and again.shards_run == 1 and again.shards_skipped == 2
    assert validate_output(out)["ok"]


def test_the_book_convicts_a_frame_only_on_a_repeated_death_with_it_alone_in_flight(tmp_path):
    """The driver's rule, on the events alone: one death never convicts; a
    serial death with the frame in flight at an earlier death does; a death
    that convicts does not spend a retry."""
    from stereo_data_engine.run.frame_events import FrameEvent
    from stereo_data_engine.ingest.plan import make_plan
    from stereo_data_engine.run.run_state import ShardBook
    from stereo_data_engine.output.storage import OutputLocation

    folder = write_image_pair_folder(tmp_path / "pairs", num_pairs=4, width=96, height=64, seed=1)
    cfg = CurateConfig(mono="none", samples_per_shard=4, max_retries=2)
    plan = make_plan(list(resolve_sources([str(folder)])), cfg)
    (tmp_path / "out").mkdir()
    book = ShardBook(plan, cfg, OutputLocation(tmp_path / "out"), [0], {}, None)

    def attempt(*events):
        assert book.next() == 0
        book.started(0)
        for key, stage in events:
            book.frame_event(0, FrameEvent(0, key, int(key[-6:]), stage, *(("kept", None) if stage == "written" else ())))

    attempt(("pairs_000000", "decode"), ("pairs_000000", "prepare"), ("pairs_000001", "decode"))
    assert book.attempt_options(0) == ({}, False)
    book.worker_died(0, "signal SIGSEGV")  # pipelined: two frames in flight, nothing convicted
    assert book.attempt_options(0) == ({}, True) and book.tally.done == 0
    attempt(("pairs_000000", "decode"), ("pairs_000000", "written"), ("pairs_000001", "decode"))
    assert book.tally.as_dict() == {"planned": 4, "done": 1, "kept": 1, "rejected": 0, "error": 0}
    book.worker_died(0, "signal SIGSEGV")  # serial, alone, and in flight before: convicted
    skip, serial = book.attempt_options(0)
    assert serial and list(skip) == ["pairs_000001"] and skip["pairs_000001"].startswith("decoder_crash: ")
    assert book.tally.done == 0 and list(book.pending) == [0] and not book.failed
    attempt(("pairs_000002", "decode"), ("pairs_000002", "prepare"), ("pairs_000002", "models"))
    book.worker_died(0, "signal SIGKILL")  # first death on this frame: a retry is spent, none convicted
    assert list(book.attempt_options(0)[0]) == ["pairs_000001"] and list(book.pending) == [0]
    attempt(("pairs_000002", "decode"), ("pairs_000002", "prepare"), ("pairs_000002", "models"))
    book.worker_died(0, "signal SIGKILL")  # again, alone: convicted in its stage, one more attempt
    reason = book.attempt_options(0)[0]["pairs_000002"]
    assert reason.startswith("worker_crash: ") and "in the models stage" in reason
    attempt(("pairs_000003", "decode"))
    book.worker_died(0, "signal SIGKILL")  # a new frame, the third unexplained death: the shard fails whole
    assert book.failed == [0] and not book.pending
    assert book.results[0]["failed"] and book.results[0]["attempts"] == 5


_HOLD_STAGING = """
import sys, time
from stereo_data_engine.output.storage import StagingRoot
root = StagingRoot()
(root.path / "sde-stage-1").mkdir()
(root.path / "sde-stage-1" / "shard-000000.tar").write_bytes(b"x" * 4096)  # a staged shard
print(root.path, flush=True)
time.sleep(600)
"""


def test_staging_left_by_a_killed_run_is_removed_and_a_live_runs_is_kept(tmp_path):
    """The folders that shards bound for a remote output are staged in: one
    whose process was SIGKILLed is removed by the next run's, one whose
    process lives is left whole, and so is a folder without a lock file."""
    from stereo_data_engine.output.storage import STAGING_PREFIX, StagingRoot, remove_dead_staging

    env = {**os.environ, "TMPDIR": str(tmp_path), "PYTHONPATH": str(ROOT)}
    holders = [subprocess.Popen([sys.executable, "-c", _HOLD_STAGING], env=env, stdout=subprocess.PIPE, text=True)
               for _ in range(2)]
    dead, live = (Path(p.stdout.readline().strip()) for p in holders)
    foreign = tmp_path / (STAGING_PREFIX + "not-ours")
    foreign.mkdir()
    try:
        os.kill(holders[0].pid, signal.SIGKILL)
        holders[0].wait()
        assert (dead / "sde-stage-1" / "shard-000000.tar").exists()  # what the kill leaves
        import tempfile
        before, tempfile.tempdir = tempfile.tempdir, str(tmp_path)
        try:
            ours = StagingRoot()
        finally:
            tempfile.tempdir = before
        assert not dead.exists()
        assert (live / "sde-stage-1" / "shard-000000.tar").read_bytes() == b"x" * 4096
        assert foreign.is_dir() and ours.path.parent == tmp_path and ours.path.is_dir()
        assert remove_dead_staging(tmp_path) == []  # ours and the live one are held
        ours.close()
        assert not ours.path.exists()
    finally:
        holders[1].kill()
        holders[1].wait()
    assert remove_dead_staging(tmp_path) == [live] and foreign.is_dir()
