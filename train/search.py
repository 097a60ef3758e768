"""Blockwise architecture search of the cost filter (Fast-FoundationStereo §3.2).

The reference filter is already split into blocks at its channel transitions:
``config.cost_filter`` is that split (the disparity transformer is one block) and
skips are wiring of :class:`train.cost_filter.CostFilter`, so block ``i`` can be
replaced by any spec with the same signature ``(in_channels, out_channels, resample)``.

Pipeline (:func:`run_search`), every stage resumable from ``RUN``::

    enumerate candidates  (candidate_specs per block, optionally restricted by a JSON file)
    Δtime                 the block's own time inside the full reference model on the
                          target device, paired with the reference block (measure_delta_time)
    train                 each candidate that is faster, alone, against the reference block
                          (train_candidate; run_candidate_task in a process pool)
    Δerror                end-to-end EPE on held-out batches with the candidate swapped in
    select                exact multiple-choice knapsack (select_architecture) + Pareto front

Files under ``RUN``::

    data/train.safetensors, data/val.safetensors   the fixed batches every task reads
    candidates/<block>_<name>/block.safetensors    trained candidate weights
    candidates/<block>_<name>/spec.json            spec + training record, written last (done marker)
    candidates/<block>_<name>/measure.json         its Δerror (keyed by the held-out data)
    timing.json                                    Δtime of every candidate (keyed by device and size)
    candidates.parquet                             one row per candidate (the search table)
    pareto.json [, pareto.png]                     the Pareto family of the budget sweep
    architecture.json, searched/                   the chosen blocks and the assembled checkpoint

Batches everywhere are dicts of tensors as :mod:`train.loader` batches them:
``left``/``right`` (B, 3, H, W) float 0–255 RGB, ``disparity`` (B, 1, H, W) px and
``valid`` (B, 1, H, W) bool (the supervised pixels). Other keys are ignored.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import functools
import hashlib
import json
import math
import os
import statistics
import time
import zlib
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn

from .checkpoint import WEIGHTS_FILE, load_student, save_student
from .config import BLOCK_KINDS, BlockSpec, StudentConfig
from .cost_filter import BlockIO, CostFilter, build_block
from .model import StudentStereo

REFERENCE = "reference"  # name of the zero-Δ candidate of every block
BATCH_KEYS = ("left", "right", "disparity", "valid")
TRANSFORMER_LAYERS = (1, 2, 3, 4, 5, 6)
TRANSFORMER_HEADS = (2, 4)
TRANSFORMER_FFN = (2, 4)
CONV_WIDTH_FACTORS = (0.5, 1.0, 2.0)
APC_DISP_KERNELS = (3, 9, 17)

Batch = Mapping[str, torch.Tensor]
Log = Callable[[str], None]


def _quiet(_: str) -> None:
    pass


# =====================================================================================
# Batches: a fixed list, stored once per run so every task (process or Ray) reads the same
# =====================================================================================
def take_batches(batches: Iterable[Batch], n: int) -> list[dict[str, torch.Tensor]]:
    """The first ``n`` batches of an iterable (e.g. a :func:`train.loader.make_loader`),
    keeping only :data:`BATCH_KEYS`, as CPU tensors."""
    if n < 1:
        raise ValueError(f"need at least one batch, got n={n}")
    out = []
    for batch in batches:
        missing = [k for k in BATCH_KEYS if k not in batch]
        if missing:
            raise ValueError(f"a batch lacks {missing} (has {sorted(batch)})")
        out.append({k: batch[k].detach().cpu() for k in BATCH_KEYS})
        if len(out) == n:
            return out
    raise ValueError(f"the data gave only {len(out)} of the {n} batches asked for")


def save_batches(batches: Sequence[Batch], path: str | Path) -> Path:
    """Write batches as one safetensors file (keys ``<index>.<name>``; ``valid`` as uint8)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {}
    for i, batch in enumerate(batches):
        for k in BATCH_KEYS:
            t = batch[k].detach().cpu().contiguous()
            state[f"{i:06d}.{k}"] = t.to(torch.uint8) if t.dtype == torch.bool else t.float()
    tmp = path.with_suffix(".tmp")
    save_file(state, str(tmp), metadata={"format": "stereo-data-engine/batches", "count": str(len(batches))})
    tmp.replace(path)  # atomic: a crashed write never leaves a half file behind
    return path


def load_batches(path: str | Path) -> list[dict[str, torch.Tensor]]:
    """Inverse of :func:`save_batches`."""
    state = load_file(str(path))
    count = 1 + max((int(k.split(".")[0]) for k in state), default=-1)
    batches = []
    for i in range(count):
        batch = {k: state[f"{i:06d}.{k}"] for k in BATCH_KEYS}
        batch["valid"] = batch["valid"].bool()
        batches.append(batch)
    return batches


@functools.lru_cache(maxsize=4)
def _load_batches_cached(path: str, mtime_ns: int) -> list[dict[str, torch.Tensor]]:
    return load_batches(path)


def batches_fingerprint(batches: Sequence[Batch]) -> str:
    """sha256 over the batches' values (not over a file's bytes): identical data, identical id."""
    h = hashlib.sha256()
    for batch in batches:
        for k in BATCH_KEYS:
            t = batch[k].detach().cpu().contiguous()
            h.update(f"{k}{tuple(t.shape)}{t.dtype}".encode())
            h.update(t.numpy().tobytes())
    return h.hexdigest()[:16]


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:16]


def _to(batch: Batch, device: torch.device) -> dict[str, torch.Tensor]:
    return {k: batch[k].to(device, non_blocking=True) for k in BATCH_KEYS}


# =====================================================================================
# The block split
# =====================================================================================
class _Captured(Exception):
    """Raised by a pre-hook to stop the model right after the cost volume is built."""


class FilterInputs(tuple):
    """``(volume, guides)``: the cost filter's input (B, C0, D, H/4, W/4) and the left
    features [(B, c_s, H/s, W/s) for s in 4, 8, 16, 32] at the padded size."""

    @property
    def volume(self) -> torch.Tensor:
        return self[0]

    @property
    def guides(self) -> list[torch.Tensor]:
        return self[1]


@torch.no_grad()
def capture_filter_inputs(model: StudentStereo, left: torch.Tensor, right: torch.Tensor) -> FilterInputs:
    """Run ``model`` up to its cost filter and return the filter's inputs.

    The model's own forward builds the volume (no copy of its front end here); a
    pre-hook on the filter records the arguments and stops the pass, so nothing
    after the volume is computed.
    """
    captured: list[tuple] = []

    def hook(_module, args):
        captured.append((args[0], list(args[1])))
        raise _Captured

    handle = model.cost_filter.register_forward_pre_hook(hook)
    try:
        model(left, right, iters=0)
    except _Captured:
        pass
    finally:
        handle.remove()
    if not captured:
        raise RuntimeError("the model never called its cost filter")
    return FilterInputs(captured[0])


def compose_blocks(
    cost_filter: CostFilter, volume: torch.Tensor, guides: Sequence[torch.Tensor], upto: int | None = None
) -> tuple[torch.Tensor, list[BlockIO]]:
    """The filter as a composition of its blocks, each run alone (:meth:`CostFilter.run_block`).

    The skip wiring is re-applied here: the input of every ``down`` block is added to
    the output of the matching ``up`` block. Equal to ``cost_filter(volume, guides)``
    when ``upto`` is None — what makes blockwise training valid.

    Args:
        volume: (B, C0, D, H, W).
        guides: left features at 1/4 .. 1/32.
        upto: stop after this block (its :class:`BlockIO` is the last one returned).
    Returns:
        The next block's input after the last block run (the filter's output when
        ``upto`` is None), and the :class:`BlockIO` of every block run.
    """
    specs = cost_filter.specs
    last = len(specs) - 1 if upto is None else upto
    if not 0 <= last < len(specs):
        raise IndexError(f"block {upto} is out of range (the filter has {len(specs)} blocks)")
    x, pending, trace = volume, [], []
    for i in range(last + 1):
        if specs[i].resample == "down":
            pending.append(x)
        y = cost_filter.run_block(i, x, guides)
        skip = pending.pop() if specs[i].resample == "up" else None
        trace.append(BlockIO(x, y, skip))
        x = y if skip is None else y + skip
    return x, trace


# =====================================================================================
# Candidate space
# =====================================================================================
def candidate_name(spec: BlockSpec) -> str:
    """A short, dot-free, unique name of a spec *within its block* (the signature is the
    block's): kind plus the fields that vary, e.g. ``apc-d9``, ``conv3d-m16``, ``dt-l2-h4-f2``."""
    if spec.kind == "disp_transformer":
        return f"dt-l{spec.layers}-h{spec.heads}-f{spec.ffn_ratio}"
    parts = [spec.kind]
    if spec.kind == "apc":
        parts.append(f"d{spec.disp_kernel}")
    if spec.mid_channels:
        parts.append(f"m{spec.mid_channels}")
    default_kernel = 4 if spec.kind == "deconv3d" and spec.resample == "up" else 3
    if spec.kernel != default_kernel:
        parts.append(f"k{spec.kernel}")
    return "-".join(parts)


def candidate_specs(spec: BlockSpec) -> list[BlockSpec]:
    """The candidate space of one block: specs with its signature, the reference itself excluded.

    Transformer block: 1–6 layers × 2 or 4 heads × FFN 2× or 4× (combinations whose
    head width is not even are skipped). Any other block: 3D convolution with 0.5×,
    1× and 2× internal width (two K=3 convolutions), axial-planar convolution with
    disparity kernel 3, 9 or 17 at 1× or 0.5× internal width (the paper's APC
    widths), a residual 3D block at 1× or 0.5× width, feature-guided excitation
    (same-scale blocks only: it cannot resample) and, for ``up`` blocks, a K=4
    transposed convolution (the paper's 3D deconv). A 1× internal width is written
    ``mid_channels=0`` for apc/res3d, so the reference block is never a duplicate.
    """
    cin, cout, resample = spec.signature
    out: list[BlockSpec] = []

    def add(**fields) -> None:
        try:
            cand = BlockSpec(in_channels=cin, out_channels=cout, resample=resample, **fields)
        except ValueError:  # e.g. a head count that does not divide the width
            return
        if cand != spec and cand not in out:
            out.append(cand)

    if spec.kind == "disp_transformer":
        for layers in TRANSFORMER_LAYERS:
            for heads in TRANSFORMER_HEADS:
                for ffn in TRANSFORMER_FFN:
                    add(kind="disp_transformer", layers=layers, heads=heads, ffn_ratio=ffn)
        return out
    half = max(1, cout // 2)
    for factor in CONV_WIDTH_FACTORS:
        add(kind="conv3d", mid_channels=max(1, round(factor * cout)))
    for kd in APC_DISP_KERNELS:
        for mid in (0, half):  # 1x and 0.5x width between the spatial and disparity convs
            add(kind="apc", disp_kernel=kd, mid_channels=mid)
    add(kind="res3d")
    add(kind="res3d", mid_channels=half)
    if resample == "none":
        add(kind="excite")
    if resample == "up":
        add(kind="deconv3d", kernel=4)
    return out


@dataclass(frozen=True)
class Candidate:
    """One block replacement (``spec``) at cost-filter block ``block``."""

    block: int
    spec: BlockSpec

    @property
    def name(self) -> str:
        return candidate_name(self.spec)

    @property
    def key(self) -> str:
        """``<block>_<name>``: the candidate's directory name under ``RUN/candidates``."""
        return f"{self.block:02d}_{self.name}"


_RESTRICTION_KEYS = {"kinds", "blocks", "exclude"}


def load_restriction(path: str | Path) -> dict:
    """Read a ``--candidates`` file: a JSON object restricting the space.

    Keys (all optional)::

        "kinds":   ["apc", "conv3d"]          only these kinds, in every block
        "blocks":  {"3": ["apc-d9", "res3d"], "5": []}
                                              only these candidate names in these blocks
                                              ([] keeps the reference block there)
        "exclude": ["conv3d-m64", "4:dt-l6-h4-f4"]
                                              names to drop everywhere, or "<block>:<name>"
    Unknown keys or kinds are errors; names are checked against the space in
    :func:`search_space`.
    """
    try:
        data = json.loads(Path(path).read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(data).__name__}")
    unknown = sorted(set(data) - _RESTRICTION_KEYS)
    if unknown:
        raise ValueError(f"{path}: unknown key(s) {unknown}; known: {sorted(_RESTRICTION_KEYS)}")
    kinds = data.get("kinds")
    if kinds is not None:
        if not isinstance(kinds, list) or not all(isinstance(k, str) for k in kinds):
            raise ValueError(f"{path}: 'kinds' must be a list of strings")
        bad = sorted(set(kinds) - set(BLOCK_KINDS))
        if bad:
            raise ValueError(f"{path}: unknown kind(s) {bad}; known: {list(BLOCK_KINDS)}")
    blocks = data.get("blocks", {})
    if not isinstance(blocks, dict) or not all(isinstance(v, list) for v in blocks.values()):
        raise ValueError(f"{path}: 'blocks' must map block indices to lists of candidate names")
    try:
        blocks = {int(k): [str(n) for n in v] for k, v in blocks.items()}
    except ValueError:
        raise ValueError(f"{path}: the keys of 'blocks' must be block indices, got {sorted(blocks)}") from None
    exclude = data.get("exclude", [])
    if not isinstance(exclude, list) or not all(isinstance(n, str) for n in exclude):
        raise ValueError(f"{path}: 'exclude' must be a list of names")
    return {"kinds": kinds, "blocks": blocks, "exclude": exclude}


def search_space(config: StudentConfig, restriction: Mapping | None = None) -> list[Candidate]:
    """Every candidate of every block of ``config.cost_filter`` (references excluded),
    filtered by a :func:`load_restriction` mapping."""
    restriction = restriction or {}
    kinds, blocks = restriction.get("kinds"), dict(restriction.get("blocks") or {})
    exclude = set(restriction.get("exclude") or ())
    n = len(config.cost_filter)
    bad_blocks = sorted(b for b in blocks if not 0 <= b < n)
    if bad_blocks:
        raise ValueError(f"candidate restriction names block(s) {bad_blocks}; the filter has blocks 0..{n - 1}")
    out = []
    for i, spec in enumerate(config.cost_filter):
        space = [Candidate(i, s) for s in candidate_specs(spec)]
        names = {c.name for c in space}
        if i in blocks:
            unknown = sorted(set(blocks[i]) - names - {REFERENCE})
            if unknown:
                raise ValueError(f"block {i} ({spec.kind}) has no candidate(s) {unknown}; its space: {sorted(names)}")
            space = [c for c in space if c.name in blocks[i]]
        if kinds is not None:
            space = [c for c in space if c.spec.kind in kinds]
        out.extend(c for c in space if c.name not in exclude and f"{i}:{c.name}" not in exclude)
    return out


# =====================================================================================
# Training one candidate
# =====================================================================================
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
        loss = objective(_to(batches[step % len(batches)], device))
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
        return float(np.mean([float(objective(_to(b, device))) for b in batches]))
    finally:
        module.train(was_training)


# --- checkpoints of candidates ------------------------------------------------------------
BLOCK_WEIGHTS = "block.safetensors"
SPEC_FILE = "spec.json"
MEASURE_FILE = "measure.json"


def candidate_dir(run: str | Path, candidate: Candidate) -> Path:
    return Path(run) / "candidates" / candidate.key


def read_candidate_record(directory: str | Path) -> dict | None:
    """The finished candidate's ``spec.json`` (None if the candidate is not finished)."""
    file = Path(directory) / SPEC_FILE
    if not file.is_file() or not (Path(directory) / BLOCK_WEIGHTS).is_file():
        return None
    return json.loads(file.read_text())


def save_candidate(directory: str | Path, block: int, spec: BlockSpec, module: nn.Module, record: dict) -> Path:
    """``block.safetensors`` then ``spec.json`` (last: its presence marks the candidate done)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()}
    save_file(state, str(directory / BLOCK_WEIGHTS), metadata={"format": "stereo-data-engine/cost-block"})
    payload = {"block": block, "name": candidate_name(spec), "spec": dataclasses.asdict(spec), **record}
    tmp = directory / (SPEC_FILE + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2) + "\n")
    tmp.replace(directory / SPEC_FILE)
    return directory


def load_candidate(directory: str | Path, reference: StudentStereo) -> tuple[BlockSpec, nn.Module]:
    """Rebuild a saved candidate for ``reference``'s filter (strict load, on the reference's device)."""
    record = read_candidate_record(directory)
    if record is None:
        raise FileNotFoundError(f"{directory} is not a finished candidate ({SPEC_FILE} or {BLOCK_WEIGHTS} missing)")
    spec = BlockSpec(**record["spec"])
    level = reference.cost_filter.levels[record["block"]]
    module = build_block(spec, reference.cost_filter.guide_channels[level])
    module.load_state_dict(load_file(str(Path(directory) / BLOCK_WEIGHTS)))
    return spec, module.to(next(reference.parameters()).device).eval()


def run_candidate_task(task: Mapping[str, Any]) -> dict:
    """Train one candidate and save it; a no-op if it is already finished (resumable).

    Self-contained on purpose — only paths and plain values in, a JSON-able dict out,
    all results on disk — so it runs the same inline, in a local process pool, or as a
    Ray task (``ray.remote(run_candidate_task)``) on shared storage.

    ``task`` keys: ``reference`` (checkpoint dir), ``reference_sha256``, ``data``
    (a :func:`save_batches` file), ``data_sha256``, ``block``, ``spec`` (BlockSpec
    fields), ``out_dir``, ``steps``, ``lr``, ``device``, ``seed``, ``threads`` (0 = keep).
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
    batches = _load_batches_cached(data, os.stat(data).st_mtime_ns)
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


# =====================================================================================
# Measuring: Δerror end to end, Δtime of the block inside the full model
# =====================================================================================
@contextlib.contextmanager
def swapped_block(model: StudentStereo, index: int, module: nn.Module) -> Iterator[StudentStereo]:
    """Temporarily put ``module`` at cost-filter block ``index`` (signature checked)."""
    old = model.cost_filter.blocks[index]
    if module.spec.signature != old.spec.signature:
        raise ValueError(f"block {index}: signature {module.spec.signature} != {old.spec.signature}")
    model.cost_filter.blocks[index] = module
    try:
        yield model
    finally:
        model.cost_filter.blocks[index] = old


@torch.inference_mode()
def evaluate_epe(model: StudentStereo, batches: Sequence[Batch], iters: int | None = None) -> float:
    """End-point error (px) of the final disparity: mean ``|d − d̄|`` over the valid
    pixels of *all* batches pooled (the :func:`train.losses.epe` definition, pooled
    across batches rather than averaged per batch). Eval mode, all refinement iterations."""
    device = next(model.parameters()).device
    was_training = model.training
    model.eval()
    total, count = 0.0, 0
    try:
        for batch in batches:
            b = _to(batch, device)
            pred = model(b["left"], b["right"], iters=iters).disparity
            err = (pred.float() - b["disparity"].float()).abs()[b["valid"]]
            total += float(err.sum())
            count += err.numel()
    finally:
        model.train(was_training)
    if count == 0:
        raise ValueError("the held-out batches have no valid pixel")
    return total / count


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class _BlockClock:
    """Times one module's own forward inside a larger pass.

    CUDA: events recorded by forward pre/post hooks (no sync inside the pass, so the
    model runs as it would); read after the pass. Elsewhere: ``perf_counter`` in the
    hooks (CPU kernels run synchronously).
    """

    def __init__(self, module: nn.Module, device: torch.device) -> None:
        self.device, self.samples, self._pending = device, [], None
        self._handles = [module.register_forward_pre_hook(self._start), module.register_forward_hook(self._stop)]

    def _start(self, *_):
        if self.device.type == "cuda":
            self._pending = [torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)]
            self._pending[0].record()
        else:
            self._pending = time.perf_counter()

    def _stop(self, *_):
        if self.device.type == "cuda":
            self._pending[1].record()
        else:
            self.samples.append(1000.0 * (time.perf_counter() - self._pending))
            self._pending = None

    def collect(self) -> None:
        """Call after the pass (and a device sync)."""
        if self.device.type == "cuda" and self._pending is not None:
            self.samples.append(self._pending[0].elapsed_time(self._pending[1]))
            self._pending = None

    def remove(self) -> None:
        for h in self._handles:
            h.remove()


@torch.inference_mode()
def measure_delta_time(
    reference_model: StudentStereo,
    block_index: int,
    module: nn.Module,
    size: tuple[int, int] = (480, 640),
    *,
    warmup: int = 3,
    repeats: int = 10,
) -> tuple[float, float]:
    """Median own time (ms) of the reference block and of ``module`` at ``block_index``,
    each measured inside a full forward of the model (refinement skipped: it runs after
    the filter and does not change a block's own time) at ``size`` (H, W), batch 1, on
    the model's device.

    Reference and candidate passes alternate (paired), so drift in a shared machine's
    speed affects both alike; ``warmup`` pairs are discarded. Weights do not matter
    for the time, so untrained candidates can be timed before any training.
    Returns ``(reference_ms, candidate_ms)``.
    """
    device = next(reference_model.parameters()).device
    model = reference_model.eval()
    ref_block = model.cost_filter.blocks[block_index]
    module = module.to(device).eval()
    h, w = size
    gen = torch.Generator(device="cpu").manual_seed(0)
    left = (torch.rand(1, 3, h, w, generator=gen) * 255).to(device)
    right = torch.roll(left, shifts=-8, dims=-1)
    clocks = {"ref": _BlockClock(ref_block, device), "cand": _BlockClock(module, device)}
    try:
        for r in range(warmup + repeats):
            for which, block in (("ref", ref_block), ("cand", module)):
                with swapped_block(model, block_index, block):
                    model(left, right, iters=0)
                _sync(device)
                clocks[which].collect()
                if r < warmup:
                    clocks[which].samples.clear()
    finally:
        for clock in clocks.values():
            clock.remove()
    return statistics.median(clocks["ref"].samples), statistics.median(clocks["cand"].samples)


def measure_delta_error(
    reference_model: StudentStereo,
    block_index: int,
    module: nn.Module,
    batches: Sequence[Batch],
    *,
    reference_epe: float | None = None,
    iters: int | None = None,
) -> tuple[float, float]:
    """``(Δerror, epe)``: EPE (px) on ``batches`` with ``module`` swapped into the full
    reference model, minus the reference's own EPE."""
    if reference_epe is None:
        reference_epe = evaluate_epe(reference_model, batches, iters)
    with swapped_block(reference_model, block_index, module.eval()):
        epe = evaluate_epe(reference_model, batches, iters)
    return epe - reference_epe, epe


@dataclass(frozen=True)
class Measurement:
    delta_error: float  # px of EPE, candidate minus reference
    delta_time_ms: float  # candidate block minus reference block, own time inside the model
    epe: float
    block_ms: float
    reference_block_ms: float


def measure_candidate(
    reference_model: StudentStereo,
    block_index: int,
    module: nn.Module,
    batches: Sequence[Batch],
    *,
    reference_epe: float | None = None,
    size: tuple[int, int] = (480, 640),
    warmup: int = 3,
    repeats: int = 10,
    iters: int | None = None,
) -> Measurement:
    """Δerror (:func:`measure_delta_error`) and Δtime (:func:`measure_delta_time`) of one candidate."""
    ref_ms, cand_ms = measure_delta_time(reference_model, block_index, module, size, warmup=warmup, repeats=repeats)
    delta_error, epe = measure_delta_error(
        reference_model, block_index, module, batches, reference_epe=reference_epe, iters=iters
    )
    return Measurement(delta_error, cand_ms - ref_ms, epe, cand_ms, ref_ms)


# =====================================================================================
# Selection: multiple-choice knapsack as an integer program
# =====================================================================================
class InfeasibleBudget(ValueError):
    """No combination of candidates meets the time budget."""


@dataclass(frozen=True)
class Selection:
    """One candidate name per block (``choice[i]`` for block ``blocks[i]``) and the totals."""

    blocks: tuple[int, ...]
    choice: tuple[str, ...]
    delta_error: float
    delta_time_ms: float
    budget_ms: float

    def as_dict(self) -> dict:
        return {
            "choice": {str(b): n for b, n in zip(self.blocks, self.choice)},
            "delta_error": self.delta_error,
            "delta_time_ms": self.delta_time_ms,
            "budget_ms": self.budget_ms,
        }


def _rows(table) -> list[dict]:
    if hasattr(table, "to_pylist"):  # a pyarrow Table
        table = table.to_pylist()
    rows = [dict(r) for r in table]
    for r in rows:
        for k in ("block", "name", "delta_error", "delta_time_ms"):
            if k not in r:
                raise ValueError(f"a candidate row lacks {k!r}: {r}")
        if not (math.isfinite(float(r["delta_error"])) and math.isfinite(float(r["delta_time_ms"]))):
            raise ValueError(f"candidate {r['block']}:{r['name']} has a non-finite Δerror or Δtime")
    return rows


TIME_RESOLUTION_MS = 1e-3  # Δtime enters the program in integer microseconds


def _knapsack_arrays(table, num_blocks: int | None):
    """Rows (with a zero-Δ reference row added to every block lacking one) and the
    arrays of the program: cost (Δerror), weight (Δtime in integer µs), membership.

    Integer weights make the budget constraint exact: a MIP solver accepts violations
    up to its feasibility tolerance (1e-6 in HiGHS), which on float milliseconds
    would let a "just below the last point" budget return the last point again. A
    microsecond is far below what any timing here resolves.
    """
    rows = _rows(table)
    blocks = sorted({int(r["block"]) for r in rows} | set(range(num_blocks or 0)))
    seen = {(int(r["block"]), r["name"]) for r in rows}
    if len(seen) != len(rows):
        raise ValueError("the candidate table has duplicate (block, name) rows")
    for b in blocks:
        if (b, REFERENCE) not in seen:
            rows.append({"block": b, "name": REFERENCE, "delta_error": 0.0, "delta_time_ms": 0.0})
    rows.sort(key=lambda r: (int(r["block"]), r["name"] != REFERENCE, r["name"]))
    cost = np.array([float(r["delta_error"]) for r in rows])
    weight = np.array([round(float(r["delta_time_ms"]) / TIME_RESOLUTION_MS) for r in rows], dtype=np.int64)
    member = np.zeros((len(blocks), len(rows)))
    for j, r in enumerate(rows):
        member[blocks.index(int(r["block"])), j] = 1.0
    return rows, blocks, cost, weight, member


def _solve_scipy(cost, weight, member, budget, error_cap=None, objective="error"):
    """HiGHS through ``scipy.optimize.milp`` (in-process), with a zero optimality gap."""
    from scipy.optimize import Bounds, LinearConstraint, milp

    weight = weight.astype(float)
    constraints = [LinearConstraint(member, 1.0, 1.0), LinearConstraint(weight[None], -np.inf, float(budget))]
    if error_cap is not None:
        constraints.append(LinearConstraint(cost[None], -np.inf, error_cap))
    res = milp(
        cost if objective == "error" else weight,
        constraints=constraints,
        integrality=np.ones_like(cost),
        bounds=Bounds(0.0, 1.0),
        options={"mip_rel_gap": 0.0},  # the default 1e-4 gap would allow a near-optimal answer
    )
    if res.status != 0 or res.x is None:
        return None
    return np.round(res.x).astype(bool)


def _solve_pulp(cost, weight, member, budget, error_cap=None, objective="error"):
    """The same program through PuLP's bundled CBC (a subprocess reading a temporary
    model file). Kept as a cross-check of the default; PuLP 3.3 deprecates its bundled
    CBC in favour of a separately installed one, hence the silenced warning."""
    import warnings

    try:
        import pulp
    except ImportError as exc:
        raise ImportError("--solver pulp needs PuLP: pip install pulp (the default solver, scipy, needs nothing more)") from exc

    prob = pulp.LpProblem("mckp", pulp.LpMinimize)
    x = [prob.add_variable(f"x{j}", 0, 1, cat="Binary") for j in range(len(cost))]
    objective_coef = cost if objective == "error" else weight
    prob += pulp.lpSum(float(objective_coef[j]) * x[j] for j in range(len(x)))
    for row in member:
        prob += pulp.lpSum(x[j] for j in np.flatnonzero(row)) == 1
    prob += pulp.lpSum(int(weight[j]) * x[j] for j in range(len(x))) <= int(budget)
    if error_cap is not None:
        prob += pulp.lpSum(float(cost[j]) * x[j] for j in range(len(x))) <= error_cap
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        prob.solve(pulp.PULP_CBC_CMD(msg=False, gapRel=0.0))
    if pulp.LpStatus[prob.status] != "Optimal":
        return None
    return np.array([round(v.value() or 0.0) for v in x], dtype=bool)


_SOLVERS = {"scipy": _solve_scipy, "pulp": _solve_pulp}


def _selection(rows, blocks, cost, weight, x, budget_ms: float, solver: str) -> Selection:
    choice = [None] * len(blocks)
    for j in np.flatnonzero(x):
        choice[blocks.index(int(rows[j]["block"]))] = rows[j]["name"]
    if any(c is None for c in choice) or int(x.sum()) != len(blocks):
        raise RuntimeError(f"the {solver} solver returned an invalid assignment")
    delta_time = float(sum(float(rows[j]["delta_time_ms"]) for j in np.flatnonzero(x)))
    return Selection(tuple(blocks), tuple(choice), float(cost[x].sum()), delta_time, float(budget_ms))


def select_architecture(table, budget_ms: float, *, solver: str = "scipy", num_blocks: int | None = None) -> Selection:
    """Exact multiple-choice knapsack: one candidate per block, minimum ΣΔerror subject
    to ΣΔtime ≤ ``budget_ms`` (negative = must be that much faster than the reference).

    ``table``: rows (dicts or a pyarrow Table) with ``block``, ``name``,
    ``delta_error``, ``delta_time_ms``; every block gets the zero-Δ ``"reference"``
    candidate if the table lacks it (and every block in ``range(num_blocks)``
    appears). Ties in Δerror go to the faster architecture (a second, lexicographic
    solve). Δtime is constrained at :data:`TIME_RESOLUTION_MS` (1 µs).
    ``solver``: ``"scipy"`` (HiGHS, in-process, the default) or ``"pulp"`` (CBC).

    Raises :class:`InfeasibleBudget` naming the minimum achievable ΣΔtime.
    """
    if solver not in _SOLVERS:
        raise ValueError(f"solver must be one of {sorted(_SOLVERS)}, got {solver!r}")
    if not math.isfinite(float(budget_ms)):
        raise ValueError(f"budget_ms must be finite, got {budget_ms}")
    rows, blocks, cost, weight, member = _knapsack_arrays(table, num_blocks)
    fastest = int(sum(weight[member[i] > 0].min() for i in range(len(blocks))))
    budget = math.floor(float(budget_ms) / TIME_RESOLUTION_MS + 1e-6)  # in µs; the float noise of ms*1000 kept out
    if budget < fastest:
        fastest_ms = fastest * TIME_RESOLUTION_MS
        raise InfeasibleBudget(
            f"no architecture meets a time budget of {float(budget_ms):+.3f} ms: the fastest combination of "
            f"candidates changes the time by {fastest_ms:+.3f} ms (use --budget-ms >= {fastest_ms:.3f})"
        )
    solve = _SOLVERS[solver]
    x = solve(cost, weight, member, budget)
    if x is None:
        raise RuntimeError(f"the {solver} solver failed on a feasible program (budget {budget_ms} ms)")
    best_error = float(cost[x].sum())
    # Lexicographic tie-break: among the least-error choices, the fastest.
    cap = best_error + 1e-9 * max(1.0, abs(best_error))
    x2 = solve(cost, weight, member, budget, error_cap=cap, objective="time")
    if x2 is not None and float(cost[x2].sum()) <= cap and int(weight[x2].sum()) <= budget:
        x = x2
    if int(weight[x].sum()) > budget:
        raise RuntimeError(f"the {solver} solver returned an assignment over the budget")
    return _selection(rows, blocks, cost, weight, x, budget_ms, solver)


def pareto_front(table, *, solver: str = "scipy", num_blocks: int | None = None, max_points: int = 1000) -> list[Selection]:
    """The exact Pareto family (ΣΔtime, ΣΔerror) by an ε-constraint budget sweep.

    Starting from an unlimited budget (the least-error architecture), each next
    budget is one time unit (1 µs) below the previous point's ΣΔtime, until no faster
    architecture exists. Points come slowest first; each minimises Δerror at its Δtime
    and is the fastest at its Δerror.
    """
    rows, _, _, weight, _ = _knapsack_arrays(table, num_blocks)
    budget = float(np.abs(weight).sum() + 1) * TIME_RESOLUTION_MS  # above any combination
    points: list[Selection] = []
    while len(points) < max_points:
        try:
            sel = select_architecture(rows, budget, solver=solver, num_blocks=num_blocks)
        except InfeasibleBudget:
            break
        points.append(sel)
        used = sum(round(float(r["delta_time_ms"]) / TIME_RESOLUTION_MS)
                   for r in rows for b, n in zip(sel.blocks, sel.choice) if r["block"] == b and r["name"] == n)
        budget = (used - 1) * TIME_RESOLUTION_MS
    return points


# =====================================================================================
# Assembly and the whole search
# =====================================================================================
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
    time_size: tuple[int, int] = (480, 640)  # (H, W) at which blocks are timed
    warmup: int = 3
    repeats: int = 10
    eval_iters: int | None = None  # refinement iterations for Δerror (None: the config's)
    solver: str = "scipy"
    require_faster: bool = True  # train only candidates faster than their block (the paper's rule)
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
               "initial_loss", "epe", "block_ms", "reference_block_ms", "chosen"]
    types = {"block": pa.int32(), "name": pa.string(), "kind": pa.string(), "spec": pa.string(), "status": pa.string(),
             "chosen": pa.bool_()}
    arrays = {c: pa.array([r.get(c) for r in rows], type=types.get(c, pa.float64())) for c in columns}
    pq.write_table(pa.table(arrays), str(path))
    return Path(path)


def plot_pareto(points: Sequence[Selection], rows: Sequence[Mapping], path: str | Path,
                chosen: Selection | None = None) -> Path | None:
    """A plot of the Pareto front, only if matplotlib is installed (returns None otherwise)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    fig, ax = plt.subplots(figsize=(6, 4))
    single = [r for r in rows if r.get("status") == "trained"]
    ax.scatter([r["delta_time_ms"] for r in single], [r["delta_error"] for r in single], s=10, c="0.7",
               label="single-block swaps")
    ax.step([p.delta_time_ms for p in points], [p.delta_error for p in points], where="post", marker="o",
            label="Pareto front")
    if chosen is not None:
        ax.scatter([chosen.delta_time_ms], [chosen.delta_error], s=80, c="red", zorder=3, label="chosen")
    ax.set_xlabel("Δtime (ms)")
    ax.set_ylabel("Δerror (EPE px)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def run_search(
    reference: str | Path,
    out: str | Path,
    train_batches: Sequence[Batch] | None,
    val_batches: Sequence[Batch] | None,
    settings: SearchSettings = SearchSettings(),
    restriction: Mapping | None = None,
    log: Log = _quiet,
) -> dict:
    """The whole search (module doc), resumable: re-running with the same ``out`` reuses
    stored data, timings, trained candidates and measurements.

    Args:
        reference: the reference student checkpoint directory.
        out: the run directory.
        train_batches, val_batches: fixed lists of batches (None: those stored in ``out``).
    Returns:
        A summary dict (reference EPE, counts, chosen architecture if ``budget_ms`` is set,
        paths of everything written).
    """
    run = Path(out)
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
    timing_key = f"{_device_name(device)}|{settings.time_size[0]}x{settings.time_size[1]}"
    timing = json.loads(timing_file.read_text()) if timing_file.is_file() else {}
    times = timing.setdefault(timing_key, {})
    for n, cand in enumerate(candidates, start=1):
        if cand.key in times:
            continue
        module = build_candidate(model, cand.block, cand.spec, settings.seed)
        ref_ms, cand_ms = measure_delta_time(model, cand.block, module, settings.time_size,
                                             warmup=settings.warmup, repeats=settings.repeats)
        times[cand.key] = {"block_ms": cand_ms, "reference_block_ms": ref_ms}
        timing_file.write_text(json.dumps(timing, indent=1) + "\n")  # after each: resumable mid-way
        log(f"timed {n}/{len(candidates)} {cand.key}: {cand_ms - ref_ms:+.3f} ms")

    def delta_t(c: Candidate) -> float:
        return times[c.key]["block_ms"] - times[c.key]["reference_block_ms"]

    eligible = [c for c in candidates if not settings.require_faster or delta_t(c) < 0]
    tasks = [
        {
            "reference": str(ref_path), "reference_sha256": ref_sha, "data": str(train_file), "data_sha256": train_fp,
            "block": c.block, "spec": dataclasses.asdict(c.spec), "out_dir": str(candidate_dir(run, c)),
            "steps": settings.steps, "lr": settings.lr, "device": settings.device,
            "seed": settings.seed, "threads": 0,
        }
        for c in eligible
    ]
    log(f"training {len(tasks)} candidates{' faster than their block' if settings.require_faster else ''} "
        f"({settings.workers} worker(s))")
    records = train_candidates(tasks, settings.workers, log)

    ref_epe = evaluate_epe(model, val, settings.eval_iters)
    measure_key = {"val_sha256": val_fp, "eval_iters": settings.eval_iters}
    rows: list[dict] = []
    for i, spec in enumerate(model.config.cost_filter):
        rows.append({"block": i, "name": REFERENCE, "kind": spec.kind, "spec": json.dumps(dataclasses.asdict(spec)),
                     "status": "reference", "delta_error": 0.0, "delta_time_ms": 0.0, "epe": ref_epe})
    by_key = {Path(t["out_dir"]).name: rec for t, rec in zip(tasks, records)}
    for cand in candidates:
        row = {"block": cand.block, "name": cand.name, "kind": cand.spec.kind,
               "spec": json.dumps(dataclasses.asdict(cand.spec)), "delta_time_ms": delta_t(cand), **times[cand.key]}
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
    front = pareto_front(selectable, solver=settings.solver, num_blocks=len(model.config.cost_filter))
    (run / "pareto.json").write_text(json.dumps([p.as_dict() for p in front], indent=2) + "\n")
    summary: dict[str, Any] = {
        "reference": str(ref_path),
        "reference_epe": ref_epe,
        "device": _device_name(device),
        "time_size": list(settings.time_size),
        "candidates": len(candidates),
        "trained": len(tasks),
        "trained_now": sum(bool(r["trained_now"]) for r in records),
        "pareto_points": len(front),
        "table": str(run / "candidates.parquet"),
        "pareto": str(run / "pareto.json"),
    }
    for r in rows:
        r["chosen"] = None
    write_table(rows, run / "candidates.parquet")  # before selecting: an infeasible budget keeps the table
    chosen = None
    if settings.budget_ms is not None:
        chosen = select_architecture(selectable, settings.budget_ms, solver=settings.solver,
                                     num_blocks=len(model.config.cost_filter))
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
    plot = plot_pareto(front, rows, run / "pareto.png", chosen)
    if plot is not None:
        summary["plot"] = str(plot)
    summary["rows"] = rows
    return summary


__all__ = [
    "REFERENCE",
    "Candidate",
    "FilterInputs",
    "InfeasibleBudget",
    "Measurement",
    "SearchSettings",
    "Selection",
    "TrainRecord",
    "assemble",
    "batches_fingerprint",
    "block_error",
    "build_candidate",
    "candidate_dir",
    "candidate_name",
    "candidate_specs",
    "capture_filter_inputs",
    "compose_blocks",
    "evaluate_epe",
    "load_batches",
    "load_candidate",
    "load_restriction",
    "measure_candidate",
    "measure_delta_error",
    "measure_delta_time",
    "pareto_front",
    "plot_pareto",
    "read_candidate_record",
    "run_candidate_task",
    "run_search",
    "save_batches",
    "save_candidate",
    "search_space",
    "select_architecture",
    "swapped_block",
    "take_batches",
    "train_candidate",
    "train_candidates",
    "write_table",
]
