"""PNG members benchmark: prints one JSON object.

Curates a generated 540×960 side-by-side clip twice with ``sde curate``
(``--teacher files:`` the clip's smooth ground truth, and the default
``sgbm``; both with the simulated ``files:`` mono, so every sample carries
``disp.png``, ``mask.png`` and the three plane maps), reads the members
back and re-encodes each map two ways, in turn on the same arrays:

- ``engine``: :func:`stereo_data_engine.writer.encode_png` (Up filter,
  ISA-L deflate level 1), what the engine writes;
- ``opencv``: ``cv2.imencode`` with the settings the engine used before
  (zlib level 1, run-length strategy, Sub filter for 16-bit and None for
  8-bit maps; libpng and the zlib that OpenCV's wheel bundles).

For each teacher and member: the median milliseconds per encode (one
thread), the bytes, and the engine/opencv ratios; ``per_frame`` sums a
sample's maps. ``views_png`` does the same for ``--image-format png``'s
left view (the stored JPEG's pixels as a natural-looking RGB image; opencv:
``cv2.imencode`` at level 3 with libpng's adaptive filters, as before).
Every engine PNG is decoded again and compared with its array (exact). Usage: python benchmarks/bench_png.py [--frames 12] [--reps 7]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from stereo_data_engine.synthetic import write_demo_clip  # noqa: E402
from stereo_data_engine.writer import encode_png  # noqa: E402

# The engine's settings before its own writer (kept here as the reference).
_OPENCV_PARAMS = {
    2: [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE,
        cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB],
    1: [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE,
        cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE],
}
MAPS = ("disp.png", "mask.png", "angle.png", "planedev.png", "planeres.png")
VIEW = "left.jpg"


def _opencv_png(array: np.ndarray) -> bytes:
    if array.ndim == 3:  # a view: the engine's old encode_image(..., "png")
        ok, buf = cv2.imencode(".png", cv2.cvtColor(array, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 3])
        assert ok
        return buf.tobytes()
    ok, buf = cv2.imencode(".png", array, _OPENCV_PARAMS[array.dtype.itemsize])
    assert ok
    return buf.tobytes()


def _curated_maps(clip, out: Path, teacher: str, frames: int) -> list[dict[str, np.ndarray]]:
    """``sde curate`` the clip; each stored sample's maps, decoded."""
    subprocess.run([
        sys.executable, "-m", "cli.main", "curate", str(clip.video), "--out", str(out), "--overwrite",
        "--stride", "1", "--fov-deg", str(clip.rig.fov_deg), "--teacher", teacher,
        "--mono", f"files:{clip.mono_dir}", "--mono-output", "inverse", "--min-consistent", "0",
        "--max-frames", str(frames), "--workers", "1"], cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
    samples: dict[str, dict[str, np.ndarray]] = {}
    for tar_path in sorted(out.glob("shard-*.tar")):
        with tarfile.open(tar_path) as tar:
            for member in tar.getmembers():
                key, ext = member.name.split(".", 1)
                if ext in MAPS or ext == VIEW:
                    data = np.frombuffer(tar.extractfile(member).read(), np.uint8)
                    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
                    samples.setdefault(key, {})[ext] = image[..., ::-1].copy() if ext == VIEW else image
    return [s for _, s in sorted(samples.items()) if set(s) == {*MAPS, VIEW}]


def _median_ms(fn, array: np.ndarray) -> float:
    t0 = time.thread_time()
    fn(array)
    return 1000.0 * (time.thread_time() - t0)


def measure(samples: list[dict[str, np.ndarray]], reps: int, members=MAPS) -> dict:
    """Per member: median ms of each encoder (alternating, ``reps`` rounds over
    every sample) and the mean bytes."""
    times = {m: {"engine": [], "opencv": []} for m in members}
    sizes = {m: {"engine": [], "opencv": []} for m in members}
    for s in samples:
        for m in members:
            new = encode_png(s[m])
            back = cv2.imdecode(np.frombuffer(new, np.uint8), cv2.IMREAD_UNCHANGED)
            back = back[..., ::-1] if back.ndim == 3 else back  # OpenCV reads colour as BGR
            assert back.dtype == s[m].dtype and np.array_equal(back, s[m]), m
            sizes[m]["engine"].append(len(new))
            sizes[m]["opencv"].append(len(_opencv_png(s[m])))
    for _ in range(reps):
        for s in samples:
            for m in members:
                times[m]["engine"].append(_median_ms(encode_png, s[m]))
                times[m]["opencv"].append(_median_ms(_opencv_png, s[m]))
    out = {}
    for m in members:
        e_ms, o_ms = float(np.median(times[m]["engine"])), float(np.median(times[m]["opencv"]))
        e_b, o_b = float(np.mean(sizes[m]["engine"])), float(np.mean(sizes[m]["opencv"]))
        out[m] = {"engine_ms": round(e_ms, 3), "opencv_ms": round(o_ms, 3), "ratio_ms": round(e_ms / o_ms, 3),
                  "engine_kB": round(e_b / 1000, 1), "opencv_kB": round(o_b / 1000, 1), "ratio_bytes": round(e_b / o_b, 3)}
    if members != MAPS:
        return out
    total = {k: sum(out[m][k] for m in MAPS) for k in ("engine_ms", "opencv_ms", "engine_kB", "opencv_kB")}
    out["per_frame"] = {**{k: round(v, 2) for k, v in total.items()},
                        "ratio_ms": round(total["engine_ms"] / total["opencv_ms"], 3),
                        "ratio_bytes": round(total["engine_kB"] / total["opencv_kB"], 3)}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=12, help="frames curated per teacher")
    ap.add_argument("--reps", type=int, default=7, help="rounds of alternating encodes over all samples")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    work = Path(tempfile.mkdtemp(prefix="sde-bench-png-"))
    clip = write_demo_clip(work / "clip", width=960, height=540, num_frames=args.frames, seed=1,
                           duplicate_frames=(), blurred_frames=())
    result = {"frames": args.frames, "size": "540x960", "reps": args.reps}
    for name, teacher in (("smooth_labels_files_teacher", f"files:{clip.gt_dir}"), ("sgbm_teacher", "sgbm")):
        samples = _curated_maps(clip, work / name, teacher, args.frames)
        result[name] = {"samples": len(samples), **measure(samples, args.reps)}
        if name.startswith("smooth"):
            result["views_png"] = measure(samples, max(1, args.reps // 2), members=(VIEW,))[VIEW]
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
