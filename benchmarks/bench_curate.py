"""Curation benchmark: prints one JSON object.

Curates a generated 540×960 side-by-side clip (SGBM teacher, simulated
monocular maps through ``files:``, heuristic sky) and reports

- frames/s and the median per-stage milliseconds (from the frames parquet);
- the engine's overhead ratio: wall time minus the time inside the teacher
  and monocular backends, over the teacher's time (single worker);
- the speed-up of 2 workers over 1 (both one thread per worker), same clip,
  same run of this script;
- peak resident memory of a single-worker run at two clip lengths (each run
  in its own process, measured with wait4), to show memory is flat in clip
  length (frames are streamed).

Usage: python benchmarks/bench_curate.py [--frames 48] [--short 16] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow.dataset as ds

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from stereo_data_engine.synthetic import write_demo_clip  # noqa: E402

STAGES = ("decode", "rectify", "teacher", "mono", "sky", "normals", "encode")


def _curate(clip, out: Path, workers: int, shards: int, frames: int, teacher: str = "sgbm", threads: int = 1) -> dict:
    """Run `sde curate` in a child process; returns wall seconds and peak RSS (MiB)."""
    cmd = [
        sys.executable, "-m", "cli.main", "curate", str(clip.video), "--out", str(out), "--overwrite",
        "--stride", "1", "--fov-deg", str(clip.rig.fov_deg), "--mono", f"files:{clip.mono_dir}",
        "--mono-output", "inverse", "--samples-per-shard", str(max(1, -(-frames // shards))),
        "--workers", str(workers), "--threads-per-worker", str(threads), "--teacher", teacher,
        "--min-consistent", "0",
    ]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"curate failed: {proc.stderr.read().decode()[-2000:]}")
    return {"wall_s": wall, "peak_rss_mib": usage.ru_maxrss / 1024.0, "cpu_s": usage.ru_utime + usage.ru_stime}


def _stage_ms(out: Path) -> tuple[dict, dict, int]:
    table = ds.dataset(sorted(str(p) for p in out.glob("shard-*.frames.parquet")), format="parquet").to_table()
    medians, totals = {}, {}
    for stage in STAGES:
        col = np.array([np.nan if v is None else v for v in table.column(f"{stage}_ms").to_pylist()], dtype=float)
        medians[stage] = float(np.nanmedian(col)) if np.isfinite(col).any() else None
        totals[stage] = float(np.nansum(col)) / 1000.0
    return medians, totals, table.num_rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=48, help="frames of the long clip")
    ap.add_argument("--short", type=int, default=16, help="frames of the short clip (memory comparison)")
    ap.add_argument("--out", type=Path, default=None, help="working folder (default: a temp folder)")
    ap.add_argument("--model-teacher", choices=("none", "tiny", "default"), default="default",
                    help="also curate with a student checkpoint as the teacher (torch: backend, random weights) "
                         "and report the share of wall time inside model calls")
    ap.add_argument("--model-frames", type=int, default=4, help="frames of the model-teacher clip")
    args = ap.parse_args()
    work = args.out or Path(tempfile.mkdtemp(prefix="sde-bench-"))
    work.mkdir(parents=True, exist_ok=True)

    no_gates = dict(duplicate_frames=(), blurred_frames=())  # every frame reaches the teacher
    long_clip = write_demo_clip(work / "long", width=960, height=540, num_frames=args.frames, seed=1, **no_gates)
    short_clip = write_demo_clip(work / "short", width=960, height=540, num_frames=args.short, seed=1, **no_gates)

    one = _curate(long_clip, work / "out1", workers=1, shards=4, frames=args.frames)
    two = _curate(long_clip, work / "out2", workers=2, shards=4, frames=args.frames)
    short = _curate(short_clip, work / "out-short", workers=1, shards=1, frames=args.short)
    medians, totals, rows = _stage_ms(work / "out1")
    model_s = totals["teacher"] + totals["mono"]
    # Time inside the engine's shard loop (excludes interpreter start-up and imports).
    engine_s = sum(json.loads(p.read_text())["elapsed_s"] for p in (work / "out1").glob("shard-*.stats.json"))
    result = {
        "clip": {"width": 960, "height": 540, "layout": "sbs", "frames": args.frames},
        "machine": {"cpus": os.cpu_count()},
        "frames_per_s_1_worker": rows / one["wall_s"],
        "frames_per_s_2_workers": rows / two["wall_s"],
        "speedup_2_over_1": one["wall_s"] / two["wall_s"],
        "stage_median_ms": medians,
        "overhead_ratio": (engine_s - model_s) / totals["teacher"],
        "overhead_ratio_incl_startup": (one["wall_s"] - model_s) / totals["teacher"],
        "wall_s": {"1_worker": one["wall_s"], "2_workers": two["wall_s"]},
        # A single worker already overlaps decode/encode with the teacher in threads,
        # so it uses more than one core: its CPU seconds over wall seconds say how much.
        "cores_used": {"1_worker": one["cpu_s"] / one["wall_s"], "2_workers": two["cpu_s"] / two["wall_s"]},
        "peak_rss_mib": {f"{args.short}_frames": short["peak_rss_mib"], f"{args.frames}_frames": one["peak_rss_mib"]},
    }
    if args.model_teacher != "none":
        from stereo_data_engine.student.checkpoint import save_student
        from stereo_data_engine.student.config import StudentConfig
        from stereo_data_engine.student.model import StudentStereo

        config = StudentConfig.default() if args.model_teacher == "default" else StudentConfig.tiny()
        ckpt = work / f"student-{args.model_teacher}"
        save_student(StudentStereo(config).eval(), ckpt)
        model_clip = write_demo_clip(work / "model", width=960, height=540, num_frames=args.model_frames, seed=2, **no_gates)
        run = _curate(model_clip, work / "out-model", workers=1, shards=1, frames=args.model_frames,
                      teacher=f"torch:{ckpt}", threads=os.cpu_count() or 1)
        m_medians, m_totals, m_rows = _stage_ms(work / "out-model")
        m_engine = sum(json.loads(p.read_text())["elapsed_s"] for p in (work / "out-model").glob("shard-*.stats.json"))
        result["model_teacher"] = {
            "teacher": f"torch: student ({args.model_teacher} config, random weights), {m_rows} frames",
            "stage_median_ms": m_medians,
            "model_share_of_wall": (m_totals["teacher"] + m_totals["mono"] + m_totals["sky"]) / m_engine,
            "wall_s": run["wall_s"],
        }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
