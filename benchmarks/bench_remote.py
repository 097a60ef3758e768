"""Remote-source traffic benchmark: prints one JSON object.

A generated 540x960 side-by-side clip is put on a loopback S3 server (moto
on 127.0.0.1, behind a proxy that counts the body bytes of every GET, as in
tests/s3_server.py) and curated from there, 4 shards on one machine:

- ``plan``: bytes fetched to plan (probe) the source, per planned frame --
  before: the whole file fetched to a temporary copy and probed by OpenCV
  (the previous code path, still :func:`storage.local_copy`); after: the
  container header through ranged reads (:func:`frames.probe_remote_video`);
- ``curate``: bytes fetched by the whole ``sde curate`` run (plan and every
  shard), per planned frame -- before: ``SDE_SOURCE_CACHE_GB=0`` (each shard
  fetches a temporary copy, as before); after: the per-machine source cache
  (one fetch).

Usage: python benchmarks/bench_remote.py [--frames 24] [--shards 4] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from s3_server import BUCKET, loopback_s3  # noqa: E402
from stereo_data_engine.config import CurateConfig  # noqa: E402
from stereo_data_engine.executor import run_curation  # noqa: E402
from stereo_data_engine.frames import _probe_local, probe_source  # noqa: E402
from stereo_data_engine.sources import resolve_sources  # noqa: E402
from stereo_data_engine.storage import local_copy  # noqa: E402
from stereo_data_engine.synthetic import write_demo_clip  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--shards", type=int, default=4)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    work = args.out or Path(tempfile.mkdtemp(prefix="sde-bench-remote-"))
    clip = write_demo_clip(work / "clip", width=960, height=540, num_frames=args.frames, seed=1,
                           duplicate_frames=(), blurred_frames=())
    size = Path(clip.video).stat().st_size
    os.environ["SDE_CACHE_DIR"] = str(work / "cache")
    result = {"clip": {"width": 960, "height": 540, "layout": "sbs", "frames": args.frames, "bytes": size,
                       "shards": args.shards}}
    with loopback_s3() as (fs, proxy):
        fs.put_file(str(clip.video), f"{BUCKET}/bench/clip.mp4")
        url = f"s3://{BUCKET}/bench/clip.mp4"
        (spec,) = resolve_sources([url])

        proxy.reset_traffic()
        with local_copy(spec.path) as path:  # before: fetch whole, probe locally
            before = _probe_local(replace(spec, path=str(path)))
        plan_before = proxy.get_bytes
        proxy.reset_traffic()
        after = probe_source(spec)
        plan_after, plan_requests = proxy.get_bytes, proxy.gets
        assert before == after, (before, after)
        result["plan"] = {"bytes_per_frame_before": plan_before / args.frames,
                          "bytes_per_frame_after": plan_after / args.frames,
                          "requests_after": plan_requests, "reduction": plan_before / max(1, plan_after)}

        cfg = CurateConfig(stride=1, fov_deg=clip.rig.fov_deg, samples_per_shard=-(-args.frames // args.shards),
                           mono="none")
        runs = {}
        for name, limit in (("before", "0"), ("after", None)):
            if limit is None:
                os.environ.pop("SDE_SOURCE_CACHE_GB", None)
            else:
                os.environ["SDE_SOURCE_CACHE_GB"] = limit
            proxy.reset_traffic()
            summary = run_curation([spec], cfg, work / f"out-{name}")
            assert summary.exit_code == 0
            runs[name] = proxy.get_bytes
        os.environ.pop("SDE_SOURCE_CACHE_GB", None)
        result["curate"] = {"bytes_per_frame_before": runs["before"] / args.frames,
                            "bytes_per_frame_after": runs["after"] / args.frames,
                            "source_fetches_before": runs["before"] / size, "source_fetches_after": runs["after"] / size}
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
