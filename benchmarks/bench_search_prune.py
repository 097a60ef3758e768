"""Reference vs searched vs searched-and-pruned student: latency and held-out EPE; prints JSON.

    python benchmarks/bench_search_prune.py [--config heavy|tiny-heavy|default|tiny] [--device cpu|cuda]

What it does, end to end and on synthetic data with exact ground truth
(:mod:`stereo_data_engine.synthetic`, ray-cast scenes; held-out scenes use other seeds):

1. a reference model of ``--config`` is trained briefly (``--reference-steps``) so
   that its blocks compute something; a real run starts from a distilled checkpoint.
   The default, ``heavy``, is the method's search reference: the student with a
   teacher-like cost filter (APC Kd = 17, residual 3D blocks, a disparity
   transformer), which the search cuts down (``default`` is already light: little to remove);
2. blockwise search (:func:`train.search.run_search`) over a reduced space (the
   cheapest variants of each kind, or ``--full-space``), candidates timed at
   ``--search-time-size`` inside the full model, trained ``--search-steps`` each;
   the budget asks the filter to be ``--speedup-target`` of its blocks' time faster
   (or the fastest feasible if that is impossible);
3. the searched model's refiner pruned (``--ratio``, ``--round-to``) and retrained
   (``--retrain-steps``);
4. latency of the three at ``--height`` x ``--width`` (batch 1, inference mode,
   median of ``--runs`` after ``--warmup``; CUDA synchronised), and their EPE (px)
   on the held-out scenes.

Candidates are timed at the latency size by default: a block that is faster at a
small input can be slower at 480x640 (measured: timed at 96x160 on a CPU, the
search picked blocks that made the default student slower at 480x640).

Run time on a 2-core CPU: ``--config tiny`` about 3 minutes, ``tiny-heavy`` about
16 minutes (shared machine), the default student 15-20 minutes, ``heavy`` longer
(most of it timing candidates at 480x640); on a GPU, seconds to minutes. The accuracy numbers of such short training are only indicative.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from stereo_data_engine.student.checkpoint import save_student
from stereo_data_engine.student.config import StudentConfig
from stereo_data_engine.student.model import StudentStereo
from stereo_data_engine.synthetic import default_scene, render_frame
from train.losses import sequence_loss
from train.prune import count_parameters, prune_refiner, retrain_refiner, save_pruned
from train.search import (
    InfeasibleBudget,
    SearchSettings,
    assemble,
    candidate_name,
    candidate_specs,
    evaluate_epe,
    run_search,
    select_architecture,
)


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="heavy",
                   help="heavy (the student with the heavy teacher-like filter, the search reference), tiny-heavy "
                        "(the same structure, tiny: a fast check), default (the light student), tiny, or a config JSON")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--height", type=int, default=480, help="latency input height")
    p.add_argument("--width", type=int, default=640, help="latency input width")
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--data-size", type=int, nargs=2, default=(96, 160), metavar=("H", "W"),
                   help="size of the synthetic training/held-out frames")
    p.add_argument("--batch-size", type=int, default=2)
    p.add_argument("--train-batches", type=int, default=4)
    p.add_argument("--val-batches", type=int, default=2)
    p.add_argument("--reference-steps", type=int, default=40)
    p.add_argument("--search-steps", type=int, default=20)
    p.add_argument("--search-time-size", type=int, nargs=2, default=None, metavar=("H", "W"),
                   help="input size at which candidate blocks are timed inside the full model "
                        "(default: --height x --width; a block's speed-up at another size does not transfer)")
    p.add_argument("--search-repeats", type=int, default=3)
    p.add_argument("--full-space", action="store_true", help="search the whole candidate space")
    p.add_argument("--speedup-target", type=float, default=0.3,
                   help="budget = -(this fraction of the reference filter's block time)")
    p.add_argument("--ratio", type=float, default=0.6)
    p.add_argument("--round-to", type=int, default=8)
    p.add_argument("--retrain-steps", type=int, default=20)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--out", type=Path, help="keep the run here (default: a temporary folder)")
    p.add_argument("--seed", type=int, default=0)
    return p


def synthetic_batches(count: int, batch_size: int, size: tuple[int, int], seed: int, max_disparity: float) -> list[dict]:
    """Ray-cast scenes (no caption); valid = labelled and below the model's max disparity."""
    h, w = size
    batches = []
    for i in range(count):
        lefts, rights, disps = [], [], []
        for j in range(batch_size):
            scene = default_scene(w, h, seed=seed * 1000 + i * batch_size + j, subtitle=False)
            frame = render_frame(scene, t=0.37 * j)
            lefts.append(frame.left), rights.append(frame.right), disps.append(frame.disparity_gt)
        disp = torch.tensor(np.stack(disps))[:, None]
        batches.append({
            "left": torch.tensor(np.stack(lefts), dtype=torch.float32).permute(0, 3, 1, 2).contiguous(),
            "right": torch.tensor(np.stack(rights), dtype=torch.float32).permute(0, 3, 1, 2).contiguous(),
            "disparity": torch.nan_to_num(disp, nan=0.0),
            "valid": torch.isfinite(disp) & (disp >= 0) & (disp < max_disparity),
        })
    return batches


def train_reference(model: StudentStereo, batches: list[dict], steps: int, device: torch.device) -> list[float]:
    """A short AdamW run of the whole model on the distillation stage's loss."""
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-5)
    losses = []
    model.train()
    for step in range(steps):
        b = {k: v.to(device) for k, v in batches[step % len(batches)].items()}
        out = model(b["left"], b["right"])
        loss = sequence_loss(out, b["disparity"], b["valid"])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        losses.append(float(loss.detach()))
    return losses


def fast_restriction(config: StudentConfig) -> dict:
    """The cheapest variants per block: APC with disparity kernel 3 (1x and 0.5x), the
    half-width residual block and half-width 3D conv; the transformer with 1 or 2 layers."""
    blocks = {}
    for i, spec in enumerate(config.cost_filter):
        names = {candidate_name(s) for s in candidate_specs(spec)}
        half = max(1, spec.out_channels // 2)
        wanted = {"apc-d3", f"apc-d3-m{half}", f"res3d-m{half}", f"conv3d-m{half}",
                  "dt-l1-h2-f2", "dt-l1-h4-f2", "dt-l2-h4-f2"}
        blocks[i] = sorted(names & wanted)
    return {"blocks": blocks}


@torch.inference_mode()
def latencies_ms(models: dict[str, StudentStereo], size: tuple[int, int], runs: int, warmup: int,
                 device: torch.device) -> dict[str, float]:
    """Median forward time (ms) of each model, batch 1. The models take turns run by run,
    so a change in a shared machine's speed hits all of them alike."""
    left = torch.rand(1, 3, *size, device=device) * 255
    right = torch.roll(left, shifts=-8, dims=-1)
    times: dict[str, list[float]] = {k: [] for k in models}
    for m in models.values():
        m.eval().to(device)
    for i in range(warmup + runs):
        for name, model in models.items():
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            start = time.perf_counter()
            model(left, right)
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            if i >= warmup:
                times[name].append(1000 * (time.perf_counter() - start))
    return {k: statistics.median(v) for k, v in times.items()}


def main(args: argparse.Namespace) -> dict:
    device = torch.device(args.device)
    time_size = tuple(args.search_time_size or (args.height, args.width))
    named = {"tiny": StudentConfig.tiny, "default": StudentConfig.default, "heavy": StudentConfig.heavy,
             "tiny-heavy": StudentConfig.tiny_heavy}
    if args.config in named:
        config = named[args.config]()
    else:
        config = StudentConfig.from_json(Path(args.config).read_text())
    torch.manual_seed(args.seed)
    stages: dict[str, float] = {}
    t0 = time.perf_counter()
    size = tuple(args.data_size)
    train = synthetic_batches(args.train_batches, args.batch_size, size, args.seed + 1, config.max_disparity)
    val = synthetic_batches(args.val_batches, args.batch_size, size, args.seed + 2, config.max_disparity)
    stages["data_s"] = time.perf_counter() - t0

    tmp = None
    if args.out is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench_search_prune_")
        run = Path(tmp.name)
    else:
        run = args.out
    try:
        t0 = time.perf_counter()
        _log(f"training the reference ({args.reference_steps} steps)")
        reference = StudentStereo(config).to(device)
        ref_losses = train_reference(reference, train, args.reference_steps, device)
        save_student(reference, run / "reference")
        stages["reference_training_s"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        settings = SearchSettings(steps=args.search_steps, workers=args.workers, device=str(device),
                                  time_size=time_size, warmup=1, repeats=args.search_repeats,
                                  seed=args.seed)
        summary = run_search(run / "reference", run / "search", train, val, settings,
                             None if args.full_space else fast_restriction(config), log=_log)
        rows = [r for r in summary["rows"] if r["status"] in ("reference", "trained")]
        # Each candidate's timing pairs it with its reference block: their median is the block's time.
        ref_ms: dict[int, list[float]] = {}
        for r in summary["rows"]:
            if r.get("reference_block_ms") is not None:
                ref_ms.setdefault(r["block"], []).append(r["reference_block_ms"])
        filter_ms = sum(statistics.median(v) for v in ref_ms.values())
        budget = -args.speedup_target * filter_ms
        try:
            chosen = select_architecture(rows, budget, num_blocks=len(config.cost_filter))
        except InfeasibleBudget:
            budget = _fastest(rows) + 1e-3  # the target is out of reach: the fastest feasible instead
            chosen = select_architecture(rows, budget, num_blocks=len(config.cost_filter))
        searched = assemble(reference, chosen, run / "search")
        save_student(searched, run / "searched")
        stages["search_s"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        _log("pruning and retraining the refiner")
        pruned = prune_refiner(searched, train[: max(1, len(train) // 2)], ratio=args.ratio, round_to=args.round_to)
        retrain = retrain_refiner(pruned.model, searched, train, args.retrain_steps,
                                  kept_hidden=pruned.kept["hidden"], eval_batches=train[:2], lr=1e-3)
        save_pruned(pruned, run / "searched_pruned")
        stages["prune_s"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        _log(f"latency at {args.height}x{args.width} and held-out EPE")
        models = {"reference": reference, "searched": searched, "searched_pruned": pruned.model}
        latency = {k: round(v, 2) for k, v in
                   latencies_ms(models, (args.height, args.width), args.runs, args.warmup, device).items()}
        epe = {k: round(evaluate_epe(m.to(device), val), 4) for k, m in models.items()}
        stages["measure_s"] = time.perf_counter() - t0
    finally:
        if tmp is not None:
            tmp.cleanup()

    if device.type == "cuda":
        device_name = torch.cuda.get_device_name(device)
    else:
        device_name = f"cpu ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)"
    return {
        "benchmark": "search_prune",
        "device": device_name,
        "config": args.config,
        "height": args.height,
        "width": args.width,
        "iters": config.refiner.iterations,
        "latency_ms": latency,
        "speedup_vs_reference": {k: round(latency["reference"] / v, 3) for k, v in latency.items()},
        "epe_px_heldout": epe,
        "params": {k: sum(p.numel() for p in m.parameters()) for k, m in models.items()},
        "refiner_params": {k: count_parameters(m) for k, m in models.items()},
        "search": {
            "candidates": summary["candidates"], "trained": summary["trained"],
            "searched_blocks_ms_at_search_size": round(filter_ms, 3), "budget_ms": round(budget, 3),
            "chosen": {str(b): n for b, n in zip(chosen.blocks, chosen.choice)},
            "delta_error_px": round(chosen.delta_error, 4), "delta_time_ms": round(chosen.delta_time_ms, 3),
            "time_size": list(time_size), "steps": args.search_steps,
        },
        "prune": {"ratio": args.ratio, "round_to": args.round_to,
                  "channels_removed_fraction": round(pruned.channels_removed_fraction, 3),
                  "widths_after": pruned.widths_after,
                  "retrain_loss": [round(retrain.initial_loss, 4), round(retrain.final_loss, 4)]},
        "reference_training": {"steps": args.reference_steps,
                               "loss_first_last": [round(ref_losses[0], 3), round(ref_losses[-1], 3)]
                               if ref_losses else None},
        "stage_seconds": {k: round(v, 1) for k, v in stages.items()},
        "torch": torch.__version__,
    }


def _log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)  # progress on stderr; stdout is the JSON


def _fastest(rows: list[dict]) -> float:
    blocks = {r["block"] for r in rows}
    return sum(min(r["delta_time_ms"] for r in rows if r["block"] == b) for b in blocks)


if __name__ == "__main__":
    print(json.dumps(main(get_args_parser().parse_args())))
