"""Forward-pass latency of the default student on the current device; prints one JSON object.

    python benchmarks/bench_student.py [--height 480 --width 640 --iters 8 --runs 5 --warmup 2]

Median wall time of ``--runs`` timed forwards (inference mode, batch 1) after
``--warmup`` untimed ones. Peak memory: on CUDA the allocator's peak during the
timed runs; on CPU the process's peak resident set (includes Python and torch).
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stereo_data_engine.student.config import StudentConfig  # noqa: E402
from stereo_data_engine.student.model import StudentStereo  # noqa: E402


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--iters", type=int, default=8)
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--config", type=Path, help="a config.json instead of StudentConfig.default()")
    return p


def main(args: argparse.Namespace) -> dict:
    device = torch.device(args.device)
    config = StudentConfig.from_json(args.config.read_text()) if args.config else StudentConfig.default()
    torch.manual_seed(0)
    model = StudentStereo(config).eval().to(device)
    left = torch.rand(1, 3, args.height, args.width, device=device) * 255
    right = torch.roll(left, shifts=-8, dims=-1)

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    times = []
    with torch.inference_mode():
        for i in range(args.warmup + args.runs):
            if i == args.warmup and device.type == "cuda":
                torch.cuda.reset_peak_memory_stats(device)
            sync()
            start = time.perf_counter()
            model(left, right, iters=args.iters)
            sync()
            if i >= args.warmup:
                times.append(time.perf_counter() - start)

    if device.type == "cuda":
        device_name = torch.cuda.get_device_name(device)
    else:
        device_name = f"cpu ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)"
    result = {
        "benchmark": "student_forward",
        "device": device_name,
        "backbone": config.backbone,
        "height": args.height,
        "width": args.width,
        "iters": args.iters,
        "runs": args.runs,
        "warmup": args.warmup,
        "median_ms": round(1000 * statistics.median(times), 2),
        "min_ms": round(1000 * min(times), 2),
        "params": sum(p.numel() for p in model.parameters()),
        "torch": torch.__version__,
    }
    if device.type == "cuda":
        result["peak_gpu_memory_mb"] = round(torch.cuda.max_memory_allocated(device) / 2**20, 1)
    else:
        result["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)  # KiB on Linux
    return result


if __name__ == "__main__":
    print(json.dumps(main(get_args_parser().parse_args())))
