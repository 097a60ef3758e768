"""Block-wise distillation: train one candidate block alone against the frozen reference, inline or in a process pool."""

from __future__ import annotations

import copy
import os
import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from stereo_data_engine.student.checkpoint import load_student
from stereo_data_engine.student.config import BlockSpec
from stereo_data_engine.student.cost_filter import build_block
from stereo_data_engine.student.model import StudentStereo

from .batches import Batch, load_batches_cached, to_device
from .blocks import capture_filter_inputs, compose_blocks
from .space import candidate_name
from .store import read_candidate_record, save_candidate

Log = Callable[[str], None]


def _quiet(_: str) -> None:
    pass


@dataclass(frozen=True)
class TrainRecord:
    """``initial_loss``/``train_loss``: mean loss over the first/last ``window`` steps."""

    initial_loss: float
    train_loss: float
    losses: tuple[float, ...]
    seconds: float


def _masked_smooth_l1(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """smooth-L1 (β = 1 px) averaged over the valid pixels of the batch; 0 if none."""
    err = F.smooth_l1_loss(pred, torch.where(valid, target, torch.zeros_like(target)), reduction="none", beta=1.0)
    return torch.where(valid, err, torch.zeros_like(err)).sum() / valid.sum().clamp(min=1)


def _freeze(model: nn.Module) -> nn.Module:
    for p in model.parameters():
        p.requires_grad_(False)
    return model.eval()


class _BlockObjective:
    """The loss of a block module standing in for reference block ``index``.

    Intermediate block: L2 (MSE over all elements) between its output and the
    reference block's output, both given the reference's previous block output.
    Last block: smooth-L1 between the model's resulting (initial, soft-argmin)
    disparity and the labels, with the module swapped into a frozen copy of the
    reference (the filter's tail is the model's own code, not a copy of it).
    """

    def __init__(self, reference: StudentStereo, index: int, module: nn.Module) -> None:
        self.reference = reference
        self.index = index
        self.module = module
        self.last = index == len(reference.cost_filter.blocks) - 1
        self.level = reference.cost_filter.levels[index]
        self.host = None
        if self.last:
            self.host = _freeze(copy.deepcopy(reference))
            self.host.cost_filter.blocks[index] = module  # shares the candidate's parameters

    def __call__(self, batch: Batch) -> torch.Tensor:
        if self.last:
            out = self.host(batch["left"], batch["right"], iters=0)
            return _masked_smooth_l1(out.init_disparity, batch["disparity"], batch["valid"])
        with torch.no_grad():
            volume, guides = capture_filter_inputs(self.reference, batch["left"], batch["right"])
            _, trace = compose_blocks(self.reference.cost_filter, volume, guides, upto=self.index)
        io = trace[self.index]
        return F.mse_loss(self.module(io.input, guides[self.level]), io.output)


def _candidate_seed(block: int, name: str, seed: int) -> int:
    return (zlib.crc32(f"{block}:{name}".encode()) + seed) % (2**31)


def build_candidate(reference: StudentStereo, block_index: int, spec: BlockSpec, seed: int = 0) -> nn.Module:
    """A freshly initialised module for ``spec`` at ``block_index`` (seeded by block and name)."""
    old = reference.cost_filter.blocks[block_index].spec
    if spec.signature != old.signature:
        raise ValueError(
            f"block {block_index}: a candidate must keep (in, out, resample) = {old.signature}, got {spec.signature}"
        )
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(_candidate_seed(block_index, candidate_name(spec), seed))
        level = reference.cost_filter.levels[block_index]
        return build_block(spec, reference.cost_filter.guide_channels[level])


def train_candidate(
    reference_model: StudentStereo,
    block_index: int,
    spec: BlockSpec,
    batches: Sequence[Batch],
    steps: int,
    *,
    lr: float = 1e-3,
    weight_decay: float = 1e-4,
    device: str | torch.device | None = None,
    seed: int = 0,
    window: int = 10,
) -> tuple[nn.Module, TrainRecord]:
    """Train a candidate for block ``block_index`` alone (see :class:`_BlockObjective`).

    The reference is frozen and left unchanged; batches are cycled for ``steps``
    AdamW steps (gradients clipped at norm 1). Returns the trained module (eval mode,
    on ``device``) and its :class:`TrainRecord`.
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if not batches:
        raise ValueError("no training batches")
    device = torch.device(device) if device is not None else next(reference_model.parameters()).device
    reference = _freeze(copy.deepcopy(reference_model).to(device))
    module = build_candidate(reference, block_index, spec, seed).to(device).train()
    objective = _BlockObjective(reference, block_index, module)
    optimizer = torch.optim.AdamW(module.parameters(), lr=lr, weight_decay=weight_decay)
    losses = []
    start = time.perf_counter()
    for step in range(steps):
        loss = objective(to_device(batches[step % len(batches)], device))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(module.parameters(), 1.0)
        optimizer.step()
        losses.append(float(loss.detach()))
    w = max(1, min(window, len(losses) // 2 or 1))
    record = TrainRecord(
        initial_loss=float(np.mean(losses[:w])),
        train_loss=float(np.mean(losses[-w:])),
        losses=tuple(losses),
        seconds=time.perf_counter() - start,
    )
    return module.eval(), record


@torch.no_grad()
def block_error(reference_model: StudentStereo, block_index: int, module: nn.Module, batches: Sequence[Batch]) -> float:
    """Mean of the training objective of ``module`` at ``block_index`` over ``batches``
    (no update; the module in eval mode): L2 to the reference block, smooth-L1 for the last."""
    device = next(reference_model.parameters()).device
    reference = reference_model.eval()
    was_training = module.training
    objective = _BlockObjective(reference, block_index, module.eval())
    try:
        return float(np.mean([float(objective(to_device(b, device))) for b in batches]))
    finally:
        module.train(was_training)


def run_candidate_task(task: Mapping[str, Any]) -> dict:
    """Train one candidate and save it; a no-op if it is already finished (resumable).

    Self-contained on purpose — only paths and plain values in, a JSON-able dict out,
    all results on disk — so it runs the same inline, in a local process pool, or as a
    Ray task (``ray.remote(run_candidate_task)``) on shared storage.

    ``task`` keys: ``reference`` (checkpoint dir), ``reference_sha256``, ``data``
    (a :func:`save_batches` file), ``data_sha256``, ``block``, ``spec`` (BlockSpec
    fields), ``out_dir``, ``steps``, ``lr``, ``device``, ``seed``, ``threads`` (0 = keep);
    optionally ``trainer_rank`` (the torchrun rank given the task, kept in the record).
    Returns the candidate's ``spec.json`` content plus ``"trained_now"``.
    """
    spec = BlockSpec(**task["spec"])
    existing = read_candidate_record(task["out_dir"])
    if existing is not None:
        if BlockSpec(**existing["spec"]) != spec or existing["block"] != task["block"]:
            raise RuntimeError(f"{task['out_dir']} holds another candidate ({existing['name']} at block {existing['block']})")
        if existing.get("reference_sha256") != task["reference_sha256"]:
            raise RuntimeError(
                f"{task['out_dir']} was trained against another reference model; use a new --out or delete it"
            )
        return {**existing, "trained_now": False}
    if task.get("threads"):
        torch.set_num_threads(int(task["threads"]))
    reference = load_student(task["reference"], map_location=task["device"])
    data = str(task["data"])
    batches = load_batches_cached(data, os.stat(data).st_mtime_ns)
    module, record = train_candidate(
        reference, int(task["block"]), spec, batches, int(task["steps"]),
        lr=float(task["lr"]), device=task["device"], seed=int(task["seed"]),
    )
    payload = {
        "steps": int(task["steps"]),
        "lr": float(task["lr"]),
        "initial_loss": record.initial_loss,
        "train_loss": record.train_loss,
        "train_seconds": round(record.seconds, 3),
        "objective": "smooth_l1_disparity" if int(task["block"]) == len(reference.cost_filter.blocks) - 1 else "l2_block_output",
        "reference_sha256": task["reference_sha256"],
        "data_sha256": task["data_sha256"],
    }
    if "trainer_rank" in task:
        payload["trainer_rank"] = int(task["trainer_rank"])
    save_candidate(task["out_dir"], int(task["block"]), spec, module, payload)
    return {**read_candidate_record(task["out_dir"]), "trained_now": True}


def train_candidates(tasks: Sequence[Mapping[str, Any]], workers: int = 1, log: Log = _quiet) -> list[dict]:
    """Run :func:`run_candidate_task` for every task: inline for ``workers <= 1``, else in a
    local pool of ``workers`` spawned processes (spawn: a forked torch can deadlock), each
    with ``cores // workers`` threads. Results come back in task order."""
    if workers <= 1 or len(tasks) <= 1:
        results = []
        for i, task in enumerate(tasks):
            results.append(run_candidate_task(task))
            log(f"candidate {i + 1}/{len(tasks)} {Path(task['out_dir']).name}: "
                f"{'trained' if results[-1]['trained_now'] else 'already trained'}")
        return results
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    threads = max(1, (os.cpu_count() or 1) // workers)
    tasks = [{**t, "threads": t.get("threads") or threads} for t in tasks]
    results: list[dict | None] = [None] * len(tasks)
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(run_candidate_task, t): i for i, t in enumerate(tasks)}
        for done, future in enumerate(as_completed(futures), start=1):
            i = futures[future]
            results[i] = future.result()  # re-raises a worker's exception here
            log(f"candidate {done}/{len(tasks)} {Path(tasks[i]['out_dir']).name}: "
                f"{'trained' if results[i]['trained_now'] else 'already trained'}")
    return results  # type: ignore[return-value]
