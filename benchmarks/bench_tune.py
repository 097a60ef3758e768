"""The recipe's tune stage (end-to-end training of the searched student), with and without; prints JSON.

    python benchmarks/bench_tune.py [--tune-steps 60] [--distill-steps 120] [--out DIR]

The paper does not say whether the searched network is trained as a whole
after its blocks are assembled; ``sde train recipe`` does (the ``tune`` stage,
our choice). This measures what it buys, in one run of this script:

1. shards of ray-cast scenes with exact ground truth (:mod:`stereo_data_engine.synthetic`:
   planes, boxes, occlusions at many depths; a global shift cannot fit them), one
   source per scene, ``--sources`` of them; the held-out shard has other scenes;
2. the tiny recipe (``RecipeConfig.tiny``, longer stages: ``--distill-steps`` ...)
   with ``tune_steps=0``, to the end;
3. the same RUN's distill and search copied, and the chain resumed from ``tune`` with
   ``--tune-steps``: both arms share the reference and the searched student exactly.

It reports each arm's held-out EPE (px, every supervised pixel of the held-out
batches) after every stage, and the gains: tuned against searched, and the final
(pruned and retrained) student with the tune stage against without. At this
scale (a CPU, tens of steps) the numbers say whether the stage helps a student
the search left untrained as a whole, not what it gives a full-size run.
Runs in about 4-6 minutes on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from stereo_data_engine.output.sample_format import MaskFlag  # noqa: E402
from stereo_data_engine.synthetic import default_scene, render_frame  # noqa: E402
from train.recipe import RecipeConfig, run_recipe  # noqa: E402
from train_shards import curated_sample, write_shards  # noqa: E402  (the tests' shard writer, not a copy)


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sources", type=int, default=12, help="training scenes (one source each, 2 frames per scene)")
    p.add_argument("--size", type=int, nargs=2, default=(64, 96), metavar=("H", "W"))
    p.add_argument("--distill-steps", type=int, default=120)
    p.add_argument("--search-steps", type=int, default=15)
    p.add_argument("--tune-steps", type=int, default=60)
    p.add_argument("--finetune-steps", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, help="keep both runs here (default: a temporary folder)")
    return p


def scene_samples(first_seed: int, sources: int, size: tuple[int, int]) -> list:
    """Two frames of each of ``sources`` ray-cast scenes, as curated samples whose label is the truth."""
    h, w = size
    samples = []
    for s in range(sources):
        scene = default_scene(w, h, seed=first_seed + s, subtitle=False)
        for i, t in enumerate((0.0, 0.5)):
            frame = render_frame(scene, t=t)
            label = np.where(frame.disparity_gt > 0, frame.disparity_gt, np.nan).astype(np.float32)
            flags = np.where(np.isfinite(label), MaskFlag.TEACHER_VALID | MaskFlag.NORMAL_CONSISTENT
                             | MaskFlag.LR_CONSISTENT, 0).astype(np.uint8)
            samples.append(curated_sample(f"scene{first_seed + s}", i, frame.left, frame.right, label, flags))
    return samples


def main(argv: list[str] | None = None) -> dict:
    args = get_args_parser().parse_args(argv)
    torch.set_num_threads(max(1, torch.get_num_threads()))
    work = args.out or Path(tempfile.mkdtemp(prefix="bench_tune_"))
    try:
        shards = work / "shards"
        write_shards(shards, scene_samples(100, args.sources, tuple(args.size)), per_shard=4)
        held = work / "held-out"
        write_shards(held, scene_samples(900, 3, tuple(args.size)), per_shard=6)
        h, w = args.size
        common = dict(val_shards=str(held / "shard-000000.tar"), distill_steps=args.distill_steps,
                      search_steps=args.search_steps, finetune_steps=args.finetune_steps, crop=(h, w),
                      search_crop=(h, w), search_train_batches=4, search_val_batches=3, seed=args.seed,
                      ckpt_every=max(args.distill_steps, args.tune_steps), log_every=20)
        arms = {}
        start = time.perf_counter()
        without = work / "without_tune"
        arms["without"] = run_recipe(RecipeConfig.tiny(str(shards), str(without), tune_steps=0, **common))
        with_tune = work / "with_tune"
        with_tune.mkdir(parents=True, exist_ok=True)
        for stage in ("distill", "search"):  # the same reference and searched student in both arms
            shutil.copytree(without / stage, with_tune / stage)
        arms["with"] = run_recipe(RecipeConfig.tiny(str(shards), str(with_tune), tune_steps=args.tune_steps, **common))
        seconds = time.perf_counter() - start
        epe = {arm: summary["held_out_epe_px"] for arm, summary in arms.items()}
        result = {
            "benchmark": "tune", "device": "cpu", "machine": platform.machine(), "threads": torch.get_num_threads(),
            "size": list(args.size), "sources": args.sources, "steps": {
                "distill": args.distill_steps, "search": args.search_steps, "tune": args.tune_steps,
                "finetune": args.finetune_steps},
            "held_out_epe_px": epe,
            "tune_gain_px": round(epe["with"]["search"] - epe["with"]["tune"], 4),
            "final_gain_px": round(epe["without"]["finetune"] - epe["with"]["finetune"], 4),
            "seconds": round(seconds, 1),
        }
        print(json.dumps(result, indent=1))
        return result
    finally:
        if args.out is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
