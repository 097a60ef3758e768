"""``sde train search`` and ``sde train prune``: the second and third acceleration steps.

Blockwise search of the cost filter, and structured pruning of the refiner.

Thin: options map onto :class:`train.search.SearchSettings` / the arguments of
:func:`train.prune.prune_refiner` and :func:`train.prune.retrain_refiner`; data
comes from :mod:`train.loader` (curated shards, no augmentation, seeded crops).
Register them in the ``train`` group::

    from cli.train_search_cmd import prune, search
    train_app.command("search")(search)
    train_app.command("prune")(prune)
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import List, Optional, Tuple

import typer
from rich.table import Table

from cli.console import console, fail, out_console


def _device(name: str) -> str:
    """``--device`` as the trainer reads it (:func:`train.distributed.resolve_device`), or a usage error."""
    from train.distributed import resolve_device

    try:
        return str(resolve_device(name))
    except ValueError as err:
        fail(f"--device: {err}")


def _split_shards(shards: str, val_shards: Optional[str]) -> tuple[List[str], List[str]]:
    """Training and held-out shard lists (:func:`train.recipe.split_shards`: ``--val-shards``,
    or the last tenth of ``--shards``); a usage error when they overlap or cannot be split."""
    from train.recipe import split_shards

    try:
        return split_shards(shards, val_shards)
    except ValueError as err:
        fail(str(err))


def _fixed_batches(urls: List[str], count: int, batch_size: int, crop: Tuple[int, int], seed: int):
    """``count`` batches of seeded crops, no augmentation (:func:`train.recipe.fixed_batches`:
    the same every run, so a resumed search sees the same data)."""
    from train.recipe import fixed_batches

    return fixed_batches(urls, count, batch_size, tuple(crop), seed)


def _reference(path: Path):
    from stereo_data_engine.student.checkpoint import CheckpointError, load_config

    try:
        load_config(path)
    except (FileNotFoundError, CheckpointError) as err:
        fail(f"--reference: {err}")


def _single_process(command: str) -> None:
    """Refuse to run under torchrun: every rank would do the whole work and write the same files."""
    import os

    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        fail(f"sde train {command} runs in one process (WORLD_SIZE={os.environ['WORLD_SIZE']}): under torchrun use "
             f"sde train recipe, whose {command} stage uses every rank; or run this command without torchrun")


def search(
    reference: Path = typer.Option(..., "--reference", help="Reference student checkpoint folder (config.json + model.safetensors): the trained, full-size model whose cost-filter blocks are replaced."),
    shards: str = typer.Option(..., "--shards", help="Curated shards: a brace pattern (OUT/shard-{000000..000099}.tar), a glob, a curation folder, or URLs joined by '::'. The last tenth is held out unless --val-shards is given."),
    out: Path = typer.Option(..., "--out", "-o", help="Run folder (resumable): data/, candidates/, timing.json, candidates.parquet, pareto.json, pareto.svg, architecture.json, searched/."),
    budget_ms: Optional[float] = typer.Option(None, "--budget-ms", help="Time budget: the chosen blocks' total Δtime (ms) must be <= this; negative = that much faster than the reference filter (the paper used -40 on an RTX 3090). Without it only the table and the Pareto family are written."),
    device: str = typer.Option("auto", "--device", help="Target device for training, Δtime and Δerror: auto, cpu, cuda or cuda:N. Timings are only valid for the device they were measured on."),
    candidates: Optional[Path] = typer.Option(None, "--candidates", help='JSON file restricting the space: {"kinds": [...], "blocks": {"3": ["apc-d9", ...]}, "exclude": ["conv3d-m64", "4:dt-l6-h4-f4"]}.'),
    steps: int = typer.Option(300, "--steps", help="Training steps of each candidate (alone, against its reference block)."),
    workers: int = typer.Option(1, "--workers", "-j", help="Candidates trained in parallel (local processes; each gets cores/workers threads)."),
    val_shards: Optional[str] = typer.Option(None, "--val-shards", help="Held-out shards for Δerror (same syntax as --shards); must not overlap --shards."),
    batch_size: int = typer.Option(4, "--batch-size", "-b", help="Samples per batch (training and held-out)."),
    train_batches: int = typer.Option(32, "--train-batches", help="Fixed training batches every candidate cycles through (stored in OUT/data)."),
    val_batches: int = typer.Option(8, "--val-batches", help="Held-out batches for the end-to-end Δerror (EPE, px)."),
    crop: Tuple[int, int] = typer.Option((256, 512), "--crop", help="Crop H W of the training and held-out samples."),
    lr: float = typer.Option(1e-3, "--lr", help="AdamW learning rate of candidate training."),
    time_size: Tuple[int, int] = typer.Option((480, 640), "--time-size", help="Input H W at which each block's own time inside the full model is measured."),
    warmup: int = typer.Option(3, "--warmup", help="Untimed warm-up passes per candidate."),
    repeats: int = typer.Option(10, "--repeats", help="Timed passes per candidate (median; candidate and reference alternate)."),
    eval_iters: Optional[int] = typer.Option(None, "--eval-iters", help="Refinement iterations for Δerror (default: the reference config's)."),
    require_faster: bool = typer.Option(True, "--require-faster/--allow-slower", help="Train only candidates faster than the block they replace (the paper's rule)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the data crops and the candidates' initialisation."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON on stdout."),
) -> None:
    """Blockwise architecture search of the cost filter: train every candidate block
    alone, measure its Δerror and Δtime in the full model, pick the best set for the
    budget (exact multiple-choice knapsack). Re-running the same command resumes."""
    from train.search import InfeasibleBudget, SearchSettings, load_restriction, run_search

    _single_process("search")
    if min(steps, workers, batch_size, train_batches, val_batches, repeats) < 1 or warmup < 0:
        fail("--steps, --workers, --batch-size, --train-batches, --val-batches and --repeats must be >= 1")
    _reference(reference)
    try:
        restriction = load_restriction(candidates) if candidates else None
    except (OSError, ValueError) as err:
        fail(f"--candidates: {err}")
    settings = SearchSettings(
        steps=steps, lr=lr, workers=workers, device=_device(device), budget_ms=budget_ms, time_size=tuple(time_size),
        warmup=warmup, repeats=repeats, eval_iters=eval_iters, require_faster=require_faster, seed=seed,
    )
    try:
        train_urls, val_urls = _split_shards(shards, val_shards)
        console.print(f"data: {len(train_urls)} training shard(s), {len(val_urls)} held-out shard(s)")
        train = _fixed_batches(train_urls, train_batches, batch_size, crop, seed)
        val = _fixed_batches(val_urls, val_batches, batch_size, crop, seed)
    except (FileNotFoundError, ValueError) as err:
        fail(str(err))
    start = time.perf_counter()
    try:
        summary = run_search(reference, out, train, val, settings, restriction,
                             log=lambda m: console.print(m, highlight=False))
    except InfeasibleBudget as err:
        fail(str(err))
    except ValueError as err:
        fail(str(err))
    summary["seconds"] = round(time.perf_counter() - start, 1)
    rows = summary.pop("rows")
    _print_table(rows, f"{summary['device']}: {summary['timing']}")
    if as_json:
        out_console.print_json(json.dumps(summary))
    elif "chosen" in summary:
        c = summary["chosen"]
        console.print(f"chosen: Δerror {c['delta_error']:+.4f} px, Δtime {c['delta_time_ms']:+.3f} ms "
                      f"(budget {c['budget_ms']:+.3f}); checkpoint {summary['checkpoint']}")


def _print_table(rows: list[dict], timing: str, per_block: int = 5) -> None:
    table = Table(title=f"candidates (best Δerror per block); Δtime on {timing}")
    for col in ("block", "name", "status", "Δerror px", "Δtime ms", "train loss", "chosen"):
        table.add_column(col, justify="right" if col not in ("name", "status") else "left")
    for block in sorted({r["block"] for r in rows}):
        mine = [r for r in rows if r["block"] == block]
        mine.sort(key=lambda r: (r["status"] != "reference", r.get("delta_error") is None, r.get("delta_error") or 0.0))
        for r in mine[: per_block + 1]:
            fmt = lambda v, f: "" if v is None else format(v, f)  # noqa: E731
            table.add_row(str(block), r["name"], r["status"], fmt(r.get("delta_error"), "+.4f"),
                          fmt(r.get("delta_time_ms"), "+.3f"), fmt(r.get("train_loss"), ".4f"),
                          "✓" if r.get("chosen") else "")
    console.print(table)


def prune(
    reference: Path = typer.Option(..., "--reference", help="Student checkpoint folder to prune (e.g. the searched one); it is also the unpruned teacher of the feature term."),
    shards: str = typer.Option(..., "--shards", help="Curated shards for importance and retraining (same syntax as for search). The last tenth is held out for the EPE report unless --val-shards is given."),
    out: Path = typer.Option(..., "--out", "-o", help="Run folder: pruned/ (config.json with the new widths + model.safetensors + prune.json) and prune_summary.json."),
    ratio: float = typer.Option(0.6, "--ratio", help="Fraction of the refiner's prunable channels to remove (global ranking), in [0, 1)."),
    round_to: int = typer.Option(8, "--round-to", help="Round every pruned width to a multiple of this (hardware-friendly); widths at or below it stay."),
    retrain_steps: int = typer.Option(2000, "--retrain-steps", help="Steps of a short in-process refiner-only retraining (constant lr, no checkpoints; 0 = none). The full retrain is `sde train distill --init OUT/pruned --train-only refiner --hidden-teacher REFERENCE --no-init-loss` (schedule, resume, AMP, augmentation), as `sde train recipe` runs it."),
    importance_batches: int = typer.Option(16, "--importance-batches", help="Batches whose Taylor importance is accumulated (full model, all iterations)."),
    val_shards: Optional[str] = typer.Option(None, "--val-shards", help="Held-out shards for the EPE before/after (same syntax as --shards)."),
    val_batches: int = typer.Option(8, "--val-batches", help="Held-out batches for the EPE report (0 = skip)."),
    batch_size: int = typer.Option(4, "--batch-size", "-b", help="Samples per batch."),
    crop: Tuple[int, int] = typer.Option((256, 512), "--crop", help="Crop H W of the samples."),
    iters: Optional[int] = typer.Option(None, "--iters", help="Refinement iterations for importance and retraining (default: the config's)."),
    lr: float = typer.Option(1e-4, "--lr", help="AdamW learning rate of the retraining."),
    gamma: float = typer.Option(0.9, "--gamma", help="Iteration weight decay: the loss weights iteration k by gamma^(K-k)."),
    lam: float = typer.Option(0.1, "--lambda", help="Weight of the hidden-state matching term (the unpruned refiner's hidden states, kept channels)."),
    device: str = typer.Option("auto", "--device", help="auto, cpu, cuda or cuda:N."),
    seed: int = typer.Option(0, "--seed", help="Seed of the data crops and order."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON on stdout."),
) -> None:
    """Structured pruning of the ConvGRU refiner (Torch-Pruning dependency graph plus the
    recurrence constraints, first-order Taylor importance, global ranking), then
    refiner-only retraining. The result loads like any other student checkpoint."""
    _single_process("prune")
    import torch

    from stereo_data_engine.student.checkpoint import load_student
    from train.loader import AugmentConfig, CuratedShards, make_loader
    from train.prune import prune_refiner, retrain_refiner, save_pruned
    from train.search import evaluate_epe

    if not 0.0 <= ratio < 1.0:
        fail(f"--ratio must be in [0, 1), got {ratio}")
    if round_to < 1 or importance_batches < 1 or batch_size < 1 or retrain_steps < 0 or val_batches < 0:
        fail("--round-to, --importance-batches and --batch-size must be >= 1; --retrain-steps, --val-batches >= 0")
    _reference(reference)
    dev = _device(device)
    torch.manual_seed(seed)
    try:
        if val_batches:
            train_urls, val_urls = _split_shards(shards, val_shards)
        else:
            from train.loader import expand_shards

            train_urls, val_urls = expand_shards(shards), []
        imp_batches = _fixed_batches(train_urls, importance_batches, batch_size, crop, seed)
        held_out = _fixed_batches(val_urls, val_batches, batch_size, crop, seed) if val_batches else []
    except (FileNotFoundError, ValueError) as err:
        fail(str(err))
    model = load_student(reference, map_location=dev).eval()
    start = time.perf_counter()
    result = prune_refiner(model, imp_batches, ratio=ratio, round_to=round_to, iters=iters, gamma=gamma)
    console.print(f"pruned widths {result.widths_before} -> {result.widths_after}; refiner parameters "
                  f"{result.params_before:,} -> {result.params_after:,}", highlight=False)
    retrain = None
    if retrain_steps:
        # A fresh stream (other seed than the importance batches) for retraining.
        stream = CuratedShards(train_urls, augment=AugmentConfig.off(crop=tuple(crop)), seed=seed + 1)
        loader = ({k: b[k] for k in ("left", "right", "disparity", "valid")} for b in make_loader(stream, batch_size))
        retrain = retrain_refiner(result.model, model, loader, retrain_steps, kept_hidden=result.kept["hidden"],
                                  eval_batches=imp_batches[: min(4, len(imp_batches))], lr=lr, gamma=gamma,
                                  lam=lam, iters=iters, log=lambda m: console.print(m, highlight=False))
    summary = {"reference": str(reference), **result.as_dict(), "seconds": None}
    summary.pop("kept")
    if retrain is not None:
        summary.update(retrain_steps=retrain_steps, retrain_initial_loss=retrain.initial_loss,
                       retrain_final_loss=retrain.final_loss)
    if held_out:
        summary.update(epe_reference=evaluate_epe(model, held_out, iters),
                       epe_pruned=evaluate_epe(result.model, held_out, iters))
    path = save_pruned(result, out / "pruned", extra={k: v for k, v in summary.items() if k.startswith("retrain")})
    summary.update(checkpoint=str(path), seconds=round(time.perf_counter() - start, 1))
    (out / "prune_summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if as_json:
        out_console.print_json(json.dumps(summary))
    else:
        console.print(f"pruned checkpoint {path}")


__all__ = ["prune", "search"]
