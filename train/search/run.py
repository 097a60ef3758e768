"""The whole search, resumable from its run directory: time, train, measure, select, assemble; the table and the Pareto plot."""

from __future__ import annotations

import copy
import dataclasses
import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from stereo_data_engine.inspect import svgplot
from stereo_data_engine.student.checkpoint import WEIGHTS_FILE, load_student, save_student
from stereo_data_engine.student.model import StudentStereo

from ..distributed import Ranks
from .batches import Batch, batches_fingerprint, file_sha256, load_batches, save_batches
from .blockwise import build_candidate, train_candidates
from .knapsack import Selection, pareto_front, select_architecture
from .measure import evaluate_epe, measure_delta_error, time_pairs, warm_up
from .space import REFERENCE, Candidate, search_space
from .store import MEASURE_FILE, candidate_dir, load_candidate

Log = Callable[[str], None]


def _quiet(_: str) -> None:
    pass


def assemble(reference_model: StudentStereo, selection: Selection, run: str | Path) -> StudentStereo:
    """A copy of the reference with every chosen candidate's trained block swapped in;
    its ``config`` records the new blocks (a regular student checkpoint once saved)."""
    model = copy.deepcopy(reference_model)
    for block, name in zip(selection.blocks, selection.choice):
        if name == REFERENCE:
            continue
        directory = Path(run) / "candidates" / f"{block:02d}_{name}"
        spec, module = load_candidate(directory, model)
        model.replace_cost_block(block, spec)
        model.cost_filter.blocks[block].load_state_dict(module.state_dict())
    return model


@dataclass(frozen=True)
class SearchSettings:
    """Knobs of :func:`run_search` (the CLI maps its options onto these)."""

    steps: int = 300  # training steps per candidate
    lr: float = 1e-3
    workers: int = 1  # parallel training processes
    device: str = "cpu"
    budget_ms: float | None = None  # None: table and Pareto family only, no assembly
    # Alternative budget: Δτ = −fraction × the reference blocks' own time (what a device-independent
    # recipe can ask for: "half as slow"); used when budget_ms is None.
    budget_fraction: float | None = None
    time_size: tuple[int, int] = (480, 640)  # (H, W) at which blocks are timed
    warmup: int = 3  # discarded pairs per candidate
    repeats: int = 10
    model_warmup: int = 10  # untimed full forwards of the model before the first candidate is timed
    eval_iters: int | None = None  # refinement iterations for Δerror (None: the config's)
    require_faster: bool = True  # train only candidates faster than their block (the paper's rule)
    fp16: bool = True  # time under fp16 autocast on CUDA (the deployed precision); CPU: float32
    seed: int = 0


def _prepare_data(run: Path, name: str, batches: Sequence[Batch] | None) -> tuple[Path, str]:
    path = run / "data" / f"{name}.safetensors"
    if path.is_file():
        stored = load_batches(path)
        fp = batches_fingerprint(stored)
        if batches is not None and batches_fingerprint(batches) != fp:
            raise RuntimeError(f"{run} was started with other {name} data ({path}); use a new --out")
        return path, fp
    if batches is None:
        raise ValueError(f"no {name} batches given and none stored in {path}")
    save_batches(batches, path)
    return path, batches_fingerprint(batches)


def _device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"{device.type} ({torch.get_num_threads()} threads)"


def write_table(rows: Sequence[Mapping], path: str | Path) -> Path:
    """The candidates table as parquet (columns of :func:`run_search`)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    columns = ["block", "name", "kind", "spec", "status", "delta_error", "delta_time_ms", "train_loss",
               "initial_loss", "epe", "block_ms", "reference_block_ms", "delta_time_q25_ms", "delta_time_q75_ms",
               "pairs", "chosen"]
    types = {"block": pa.int32(), "name": pa.string(), "kind": pa.string(), "spec": pa.string(), "status": pa.string(),
             "pairs": pa.int32(), "chosen": pa.bool_()}
    arrays = {c: pa.array([r.get(c) for r in rows], type=types.get(c, pa.float64())) for c in columns}
    pq.write_table(pa.table(arrays), str(path))
    return Path(path)


def plot_pareto(points: Sequence[Selection], rows: Sequence[Mapping], path: str | Path,
                chosen: Selection | None = None) -> Path:
    """``pareto.svg``: Δerror against Δtime of the single-block swaps (grey), the
    Pareto front (blue steps, slowest first as :func:`pareto_front` returns it),
    the reference at (0, 0) and the chosen architecture (red ring). Drawn by
    :mod:`~stereo_data_engine.inspect.svgplot`, which needs no plotting library."""
    single = [r for r in rows if r.get("status") == "trained" and r.get("delta_error") is not None]
    series = [
        ("single-block swaps", [r["delta_time_ms"] for r in single], [r["delta_error"] for r in single], svgplot.GREY,
         "points"),
        ("Pareto front", [p.delta_time_ms for p in points], [p.delta_error for p in points], svgplot.BLUE, "steps"),
        ("reference", [0.0], [0.0], svgplot.GREEN, "ring"),
    ]
    if chosen is not None:
        series.append(("chosen", [chosen.delta_time_ms], [chosen.delta_error], svgplot.RED, "ring"))
    chart = svgplot.scatter(series, title="Pareto front of the block search", x_label="Δtime (ms)",
                            y_label="Δerror (EPE px)")
    Path(path).write_text(svgplot.document(chart), encoding="utf-8")
    return Path(path)


@dataclass
class _Plan:
    """What rank 0 knows after timing (:func:`_time_and_plan`), for :func:`_measure_and_select`."""

    model: StudentStereo
    ref_path: Path
    val: list[Batch]
    val_fp: str
    candidates: list[Candidate]
    times: dict[str, dict]
    reference_filter_ms: float
    budget_ms: float | None
    precision: str
    tasks: list[dict]

    def delta_t(self, c: Candidate) -> float:
        return self.times[c.key]["block_ms"] - self.times[c.key]["reference_block_ms"]


def _time_and_plan(reference: str | Path, run: Path, train_batches: Sequence[Batch] | None,
                   val_batches: Sequence[Batch] | None, settings: SearchSettings, restriction: Mapping | None,
                   log: Log) -> _Plan:
    """Store the data, time every candidate (resumable) and list the training tasks."""
    run.mkdir(parents=True, exist_ok=True)
    device = torch.device(settings.device)
    ref_path = Path(reference)
    ref_sha = file_sha256(ref_path / WEIGHTS_FILE)
    model = load_student(ref_path, map_location=device).eval()
    train_file, train_fp = _prepare_data(run, "train", train_batches)
    val_file, val_fp = _prepare_data(run, "val", val_batches)
    val = load_batches(val_file)
    candidates = search_space(model.config, restriction)
    log(f"{len(candidates)} candidates over {len(model.config.cost_filter)} blocks")

    # Δtime first: it needs no training, and the paper trains only faster candidates.
    timing_file = run / "timing.json"
    precision = "fp16" if device.type == "cuda" and settings.fp16 else "fp32"
    timing_key = f"{_device_name(device)}|{settings.time_size[0]}x{settings.time_size[1]}|{precision}"
    timing = json.loads(timing_file.read_text()) if timing_file.is_file() else {}
    times = timing.setdefault(timing_key, {})
    warmed = False
    for n, cand in enumerate(candidates, start=1):
        if cand.key in times:
            continue
        if not warmed:  # the whole model, once, before the first timed pass (also after a resume)
            warm_up(model, settings.time_size, settings.model_warmup, fp16=settings.fp16)
            warmed = True
        module = build_candidate(model, cand.block, cand.spec, settings.seed)
        paired = time_pairs(model, cand.block, module, settings.time_size, warmup=settings.warmup,
                            repeats=settings.repeats, fp16=settings.fp16)
        times[cand.key] = paired.as_dict()
        timing_file.write_text(json.dumps(timing, indent=1) + "\n")  # after each: resumable mid-way
        log(f"timed {n}/{len(candidates)} {cand.key}: {paired.delta_ms:+.3f} ms "
            f"(pairs' quartiles {paired.delta_q25_ms:+.3f} .. {paired.delta_q75_ms:+.3f})")

    # Each block's own time in the reference (median over its paired measurements).
    reference_ms = {}
    for cand in candidates:
        reference_ms.setdefault(cand.block, []).append(times[cand.key]["reference_block_ms"])
    reference_filter_ms = float(sum(sorted(v)[len(v) // 2] for v in reference_ms.values()))
    budget_ms = settings.budget_ms
    if budget_ms is None and settings.budget_fraction is not None:
        budget_ms = -settings.budget_fraction * reference_filter_ms
        log(f"budget: {settings.budget_fraction:.0%} of the searched blocks' {reference_filter_ms:.3f} ms "
            f"-> Δτ = {budget_ms:+.3f} ms")

    plan = _Plan(model, ref_path, val, val_fp, candidates, times, reference_filter_ms, budget_ms, precision, [])
    eligible = [c for c in candidates if not settings.require_faster or plan.delta_t(c) < 0]
    plan.tasks = [
        {
            "reference": str(ref_path), "reference_sha256": ref_sha, "data": str(train_file), "data_sha256": train_fp,
            "block": c.block, "spec": dataclasses.asdict(c.spec), "out_dir": str(candidate_dir(run, c)),
            "steps": settings.steps, "lr": settings.lr, "device": settings.device,
            "seed": settings.seed, "threads": 0,
        }
        for c in eligible
    ]
    return plan


def _train_share(tasks: list[dict], settings: SearchSettings, ranks: Ranks, log: Log) -> list[dict]:
    """This rank's share of the tasks, trained: the i-th task by rank i % world size (each
    into its own candidate folder); all of them in one process."""
    env = ranks.env
    if not env.distributed:
        return train_candidates(tasks, settings.workers, log)
    share = [{**t, "trainer_rank": env.rank} for t in tasks[env.rank::env.world_size]]
    return train_candidates(share, settings.workers, lambda m: log(f"rank {env.rank}: {m}"))


def _measure_and_select(plan: _Plan, records: list[dict], run: Path, settings: SearchSettings) -> dict:
    """Δerror of every trained candidate (resumable), the table, the Pareto family and,
    with a budget, the chosen architecture assembled; returns the summary."""
    model, val, candidates, times = plan.model, plan.val, plan.candidates, plan.times
    device = torch.device(settings.device)
    ref_epe = evaluate_epe(model, val, settings.eval_iters)
    measure_key = {"val_sha256": plan.val_fp, "eval_iters": settings.eval_iters}
    rows: list[dict] = []
    for i, spec in enumerate(model.config.cost_filter):
        rows.append({"block": i, "name": REFERENCE, "kind": spec.kind, "spec": json.dumps(dataclasses.asdict(spec)),
                     "status": "reference", "delta_error": 0.0, "delta_time_ms": 0.0, "epe": ref_epe})
    by_key = {Path(t["out_dir"]).name: rec for t, rec in zip(plan.tasks, records)}
    for cand in candidates:
        row = {"block": cand.block, "name": cand.name, "kind": cand.spec.kind,
               "spec": json.dumps(dataclasses.asdict(cand.spec)), "delta_time_ms": plan.delta_t(cand),
               **times[cand.key]}
        if cand.key not in by_key:
            rows.append({**row, "status": "slower", "delta_error": None})
            continue
        rec = by_key[cand.key]
        directory = candidate_dir(run, cand)
        stored = json.loads((directory / MEASURE_FILE).read_text()) if (directory / MEASURE_FILE).is_file() else None
        if stored is None or stored.get("key") != measure_key:
            _, module = load_candidate(directory, model)
            delta_error, epe = measure_delta_error(model, cand.block, module, val,
                                                   reference_epe=ref_epe, iters=settings.eval_iters)
            stored = {"key": measure_key, "delta_error": delta_error, "epe": epe, "reference_epe": ref_epe}
            (directory / MEASURE_FILE).write_text(json.dumps(stored, indent=2) + "\n")
        rows.append({**row, "status": "trained", "delta_error": stored["delta_error"], "epe": stored["epe"],
                     "train_loss": rec["train_loss"], "initial_loss": rec["initial_loss"]})

    selectable = [r for r in rows if r["status"] in ("reference", "trained")]
    front = pareto_front(selectable, num_blocks=len(model.config.cost_filter))
    (run / "pareto.json").write_text(json.dumps([p.as_dict() for p in front], indent=2) + "\n")
    summary: dict[str, Any] = {
        "reference": str(plan.ref_path),
        "reference_epe": ref_epe,
        "device": _device_name(device),
        "timing_device": device.type,  # timings are only valid for the device they were measured on
        "timing": f"{'CUDA events' if device.type == 'cuda' else 'CPU perf_counter'}, {plan.precision}, "
                  f"median of {settings.repeats} alternating pairs after {settings.model_warmup} whole-model "
                  f"warm-up passes and {settings.warmup} warm-up pairs per candidate; cuDNN autotuner on",
        "reference_blocks_ms": plan.reference_filter_ms,
        "time_size": list(settings.time_size),
        "candidates": len(candidates),
        "trained": len(plan.tasks),
        "trained_now": sum(bool(r["trained_now"]) for r in records),
        "pareto_points": len(front),
        "table": str(run / "candidates.parquet"),
        "pareto": str(run / "pareto.json"),
    }
    for r in rows:
        r["chosen"] = None
    write_table(rows, run / "candidates.parquet")  # before selecting: an infeasible budget keeps the table
    chosen = None
    if plan.budget_ms is not None:
        chosen = select_architecture(selectable, plan.budget_ms, num_blocks=len(model.config.cost_filter))
        picked = set(zip(chosen.blocks, chosen.choice))
        for r in rows:
            r["chosen"] = (r["block"], r["name"]) in picked
        searched = assemble(model, chosen, run)
        save_student(searched, run / "searched")
        architecture = {**chosen.as_dict(), "reference_epe": ref_epe, "config": searched.config.to_dict()}
        (run / "architecture.json").write_text(json.dumps(architecture, indent=2) + "\n")
        summary.update(chosen=chosen.as_dict(), checkpoint=str(run / "searched"),
                       architecture=str(run / "architecture.json"))
        write_table(rows, run / "candidates.parquet")
    summary["plot"] = str(plot_pareto(front, rows, run / "pareto.svg", chosen))
    summary["rows"] = rows
    return summary


def run_search(
    reference: str | Path,
    out: str | Path,
    train_batches: Sequence[Batch] | None,
    val_batches: Sequence[Batch] | None,
    settings: SearchSettings = SearchSettings(),
    restriction: Mapping | None = None,
    log: Log = _quiet,
    ranks: Ranks | None = None,
) -> dict:
    """The whole search (module doc), resumable: re-running with the same ``out`` reuses
    stored data, timings, trained candidates and measurements.

    Under torchrun every rank calls it with the same ``ranks``
    (:class:`train.distributed.Ranks`; None: one process): rank 0 alone stores the data
    and times every candidate (one device, one clock: Δtimes that compare), the ranks
    split the training (:func:`_train_share`), and rank 0 alone measures Δerror, selects
    and assembles while the others wait. Only rank 0 needs the batches and logs, but for
    the other ranks' own training lines (``rank N: ...``).

    Args:
        reference: the reference student checkpoint directory.
        out: the run directory.
        train_batches, val_batches: fixed lists of batches (None: those stored in ``out``).
    Returns:
        A summary dict (reference EPE, counts, chosen architecture if ``budget_ms`` is set,
        paths of everything written); rank 0's on every rank.
    """
    ranks = ranks or Ranks()
    run = Path(out)
    plan: _Plan | None = None

    def time_candidates() -> list[dict]:
        nonlocal plan
        plan = _time_and_plan(reference, run, train_batches, val_batches, settings, restriction, log)
        per_rank = f" on each of {ranks.env.world_size} ranks" if ranks.env.distributed else ""
        log(f"training {len(plan.tasks)} candidates{' faster than their block' if settings.require_faster else ''} "
            f"({settings.workers} worker(s){per_rank})")
        return plan.tasks

    tasks = ranks.on_main(time_candidates, "search timing")
    shares = ranks.on_every(lambda: _train_share(tasks, settings, ranks, log), "search training")
    world_size = ranks.env.world_size
    records = [shares[i % world_size][i // world_size] for i in range(len(tasks))]  # back in task order
    return ranks.on_main(lambda: _measure_and_select(plan, records, run, settings), "search selection")
