"""``sde train distill``: train the student on curated shards (optionally with a feature teacher).

The optional feature teacher (:mod:`train.feature_teacher`) is a frozen model
whose pyramid features the student also learns: an ONNX stereo teacher with
``features_4`` … ``features_32`` outputs (``onnx:FILE``, e.g. FoundationStereo's
feature pyramid), a stereo model in the student's checkpoint format
(``torch:CKPT``, e.g. the heavy reference the recipe trains first) or, as the
fallback, Depth Anything V2 (``hf:DIR``).

Start, three ways (never mixed up):

- fresh: ``student`` names a config (``tiny``, ``default``, a JSON, or a checkpoint
  folder whose *config only* is used); the weights are initialised.
- ``init``: a checkpoint folder whose config *and* weights are loaded, strictly
  (every tensor by name and shape; a mismatch lists the offending tensors). The
  weights carry over bit for bit. This is how a searched or pruned student is
  fine-tuned by this trainer (``train_only`` freezes the other parts).
- resume: ``RUN/checkpoints`` holds a checkpoint; the run continues from it
  (weights, optimizer, schedule, data position). ``init`` is then not read again.

Structure after the torchvision reference scripts: a config dataclass
(:class:`DistillConfig`, what ``get_args_parser`` would describe), :func:`train`
(the whole run), :func:`train_one_step` and :func:`evaluate`. Losses live in
:mod:`train.losses`, never in the model.

Run directory::

    RUN/run.json                      the DistillConfig of the run
    RUN/metrics.jsonl                 one JSON object per log step (and validation)
    RUN/checkpoints/step-00005000/    stereo_data_engine.student.checkpoint layout + training_state.pt
    RUN/student/                      the final student (config + weights only)
    RUN/tensorboard/                  when TensorBoard is installed

Loss (the method's, §3.3 / §5): ``sequence_loss`` (smooth-L1 on the initial
disparity — left out with ``init_loss=False``, as in the pruning retrain — +
Σ γ^(K−k) L1 over the K iterations, γ = ``gamma`` = 0.9) on pixels supervised by
the loader and with a target below ``max_disparity``, plus
``feature_weight`` (:data:`FEATURE_WEIGHT`, ours: the paper gives none) ×
Σ_strides MSE(proj(x_s), x̄_s) with a feature teacher — an MSE over every element,
as the paper's distillation ablation, so the weight does not scale with the
teacher's width (:func:`train.losses.feature_distillation_loss`) — plus
``hidden_weight`` (λ = 0.1, published) × Σ_k ‖h_k − h̄_k‖² with a
``hidden_teacher`` (the unpruned refiner's hidden states, the kept channels):
squared norms over channels, averaged over pixels, the way the disparity terms
average their per-pixel errors (:func:`train.losses.squared_norm_loss`).

Learning rate: AdamW (no weight decay on biases and norm parameters), linear
warm-up over ``warmup_steps``, then either ``cosine`` decay to
``min_lr_ratio × lr`` at the last step (default: smooth, no hand-picked step),
or ``step``: ×``decay_factor`` from ``decay_at × steps`` on (the teacher recipe:
×0.1 at 80%).

Exact resume: a checkpoint holds the weights, the optimizer, scheduler and
GradScaler states, the step, the RNG states and every rank's data position
(:class:`train.loader.StreamState`); the stream replays to that position, so a
run resumed at step N ends with the same weights as an uninterrupted run
(bit-exact on CPU; on CUDA up to kernel non-determinism unless
``deterministic``). Resuming requires the same configuration (only
bookkeeping fields such as ``out``, ``device``, ``log_every`` may change); the
model inputs (``init``, ``hidden_teacher``, ``feature_teacher``,
``backbone_weights``) are compared by content (:func:`input_digests`), so a run
folder copied elsewhere, its inputs with it, resumes.

Multi-GPU / multi-node: launch with ``torchrun``; with ``WORLD_SIZE > 1`` the
process group is initialised from the environment, the model is wrapped in
DistributedDataParallel, each rank reads its own shards, and only rank 0 logs
and writes checkpoints (the data positions of all ranks are gathered first);
RUN must be on a file system every node sees, as every rank reads a checkpoint
to resume.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import random
import shutil
import time
import typing
from dataclasses import dataclass, field
from itertools import islice
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from stereo_data_engine.student.checkpoint import (
    CONFIG_FILE,
    TRAINING_STATE_FILE,
    CheckpointError,
    load_config,
    load_student,
    load_training_state,
    save_student,
)
from stereo_data_engine.student.config import StudentConfig
from stereo_data_engine.student.features import load_backbone_weights
from stereo_data_engine.student.model import StudentStereo, pad_to_multiple

from .loader import (
    DEFAULT_CROP,
    AugmentConfig,
    CuratedShards,
    MixedStream,
    Reader,
    StereoFolderDataset,
    StereoStream,
    StreamState,
    SupervisionConfig,
    expand_shards,
    logical_workers,
    make_loader,
)
from .distributed import DistEnv, gather_states, init_distributed
from .feature_teacher import FeatureTeacher, load_feature_teacher
from .holdout import VAL_SPLITS, Holdout, plan_holdout
from .leakage import leakage_warnings, read_record, training_record, write_record
from .shard_index import FrameIndex
from .losses import (
    bad_pixel_rate,
    epe,
    feature_distillation_loss,
    hidden_state_loss,
    make_projections,
    sequence_loss,
)

TRAINING_STATE_FORMAT = 1
SCHEDULES = ("cosine", "step")
# λ of the feature term (an MSE over every element, train.losses.feature_distillation_loss).
# The paper does not publish it. A tiny CPU sweep (benchmarks/bench_feature_weight.py,
# figures in docs/training-recipe.md): λ 1-10 cuts the student's feature distance to the
# teacher 13-21x; after 40 steps EPE is 0.1 px worse than without (one seed). 1.0 keeps the
# two terms of the same order; to be re-measured with longer, seeded runs.
FEATURE_WEIGHT = 1.0
# Trainable parts of the student for ``train_only``: part -> its top-level modules.
PARTS: dict[str, tuple[str, ...]] = {
    "features": ("features",),
    "volume": ("concat_proj",),
    "cost_filter": ("cost_filter", "classifier"),
    "refiner": ("context", "update"),
}
PRUNE_FILE = "prune.json"  # written by train.prune.save_pruned: the kept channels of a pruned checkpoint
# Fields that may differ between a run and its resumption: they do not change
# what is computed.
RESUMABLE_CHANGES = frozenset(
    {"out", "resume", "device", "log_every", "ckpt_every", "keep_checkpoints", "val_shards", "val_every", "val_samples"}
)


@dataclass
class DistillConfig:
    """Everything a distillation run depends on (``sde train distill`` maps its options here).

    Data: ``shards`` (brace pattern, glob, directory or URLs), ``crop`` (H, W),
    ``augment`` (photometric on/off), ``spatial`` (the method's scale, stretch,
    right-view vertical jitter and occlusion erasing; ``scale_log2`` the scale
    range, see :class:`train.augment.AugmentConfig`), ``asymmetric_prob``, ``vflip_prob``,
    ``supervision``, ``shuffle_buffer``, ``num_workers`` (DataLoader workers per rank).
    Model: ``student`` (``tiny``, ``default``, a config JSON or a checkpoint folder
    whose config is used), ``backbone_weights`` (local timm weights),
    ``train_iters`` (refinement iterations; None = the config's),
    ``max_disparity`` (targets at or above are not supervised; None = the
    student's ``max_disparity``).
    Start: ``init`` (a checkpoint folder: config and weights, strict; ``student``
    must then stay ``default``), ``train_only`` (parts of :data:`PARTS` to train;
    empty = all; the others are frozen, BatchNorm statistics included).
    Teachers: ``feature_teacher`` (``onnx:FILE`` with ``features_4`` … ``features_32`` outputs,
    ``torch:CKPT`` or ``hf:DIR``: :mod:`train.feature_teacher`), ``feature_weight`` (λ of the
    feature MSE, default :data:`FEATURE_WEIGHT`);
    ``hidden_teacher`` (the unpruned checkpoint of a pruned ``init``), ``hidden_weight``;
    ``init_loss`` (the smooth-L1 term on the initial disparity).
    Mixing: ``mix`` (other shard sets, e.g. ``sde import fsd`` output, each ``(SHARDS,
    weight)``: a sample is drawn from a set with probability ``weight``, from ``shards``
    with the rest) and ``synthetic`` (a folder of ground-truth pairs, see
    :class:`train.loader.StereoFolderDataset`) drawn with probability
    ``synthetic_weight``; both through :class:`train.loader.MixedStream`.
    Validation: ``val_shards``, or ``val_split`` ``source``/``shot`` (hold out
    ``val_fraction`` of ``shards``' sources or shots, never trained on:
    :mod:`train.holdout`).
    Optimisation: see the module doc. ``grad_clip`` 0 disables clipping;
    ``amp`` applies on CUDA only (bf16 where supported, else fp16 + GradScaler).
    Bookkeeping: ``ckpt_every``, ``keep_checkpoints`` (older ones are deleted),
    ``log_every``, ``val_*`` (validation shards every ``val_every`` steps on
    ``val_samples`` full-size samples; 0 = never).
    ``device``: ``auto`` | ``cpu`` | ``cuda`` | ``cuda:N`` (under torchrun, CUDA means
    ``cuda:LOCAL_RANK``).
    """

    shards: str
    out: str
    student: str = "default"
    backbone_weights: str | None = None
    init: str | None = None
    train_only: tuple[str, ...] = ()
    feature_teacher: str | None = None
    feature_weight: float = FEATURE_WEIGHT
    hidden_teacher: str | None = None
    hidden_weight: float = 0.1
    init_loss: bool = True
    mix: tuple[tuple[str, float], ...] = ()
    synthetic: str | None = None
    synthetic_weight: float = 0.5
    steps: int = 100_000
    batch_size: int = 8
    crop: tuple[int, int] = DEFAULT_CROP
    augment: bool = True
    spatial: bool = True
    scale_log2: tuple[float, float] = (-0.2, 0.4)
    asymmetric_prob: float = 0.2
    vflip_prob: float = 0.0
    supervision: SupervisionConfig = field(default_factory=SupervisionConfig)
    shuffle_buffer: int = 256
    num_workers: int = 4
    train_iters: int | None = None
    gamma: float = 0.9
    max_disparity: float | None = None
    lr: float = 1e-4
    weight_decay: float = 1e-5
    schedule: str = "cosine"
    warmup_steps: int = 500
    min_lr_ratio: float = 0.01
    decay_at: float = 0.8
    decay_factor: float = 0.1
    grad_clip: float = 1.0
    amp: bool = True
    deterministic: bool = False
    ckpt_every: int = 5000
    keep_checkpoints: int = 3
    log_every: int = 50
    val_shards: str | None = None
    val_split: str | None = None
    val_fraction: float = 0.1
    val_every: int = 0
    val_samples: int = 64
    seed: int = 0
    device: str = "auto"
    resume: bool = True

    def __post_init__(self) -> None:
        self.crop = tuple(int(c) for c in self.crop)
        self.scale_log2 = tuple(float(v) for v in self.scale_log2)
        self.train_only = tuple(self.train_only)
        self.mix = tuple((str(urls), float(weight)) for urls, weight in self.mix)
        if isinstance(self.supervision, dict):
            self.supervision = SupervisionConfig(**self.supervision)
        problems = []
        if not self.shards:
            problems.append("shards is empty")
        if not self.out:
            problems.append("out is empty")
        for name in ("steps", "batch_size", "ckpt_every", "log_every", "keep_checkpoints", "val_samples"):
            if getattr(self, name) < 1:
                problems.append(f"{name} must be >= 1")
        for name in ("warmup_steps", "num_workers", "seed", "shuffle_buffer", "val_every"):
            if getattr(self, name) < 0:
                problems.append(f"{name} must be >= 0")
        if len(self.crop) != 2 or min(self.crop) < 1:
            problems.append(f"crop must be (H, W) > 0, got {self.crop}")
        if self.schedule not in SCHEDULES:
            problems.append(f"schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        if not self.lr > 0 or self.weight_decay < 0 or self.grad_clip < 0 or self.feature_weight < 0:
            problems.append("lr must be > 0; weight_decay, grad_clip and feature_weight >= 0")
        if self.hidden_weight < 0:
            problems.append("hidden_weight must be >= 0")
        if not 0 < self.synthetic_weight < 1:
            problems.append(f"synthetic_weight must be in (0, 1), got {self.synthetic_weight}")
        drawn = sum(w for _, w in self.mix) + (self.synthetic_weight if self.synthetic else 0.0)
        if any(not 0 < w < 1 for _, w in self.mix) or drawn >= 1:
            problems.append(f"mix weights must be in (0, 1) and leave the curated shards a share (with "
                            f"synthetic_weight they sum to {drawn:g}, must be < 1)")
        if self.val_split is not None and self.val_split not in VAL_SPLITS[1:]:
            problems.append(f"val_split must be one of {VAL_SPLITS[1:]} or None, got {self.val_split!r}")
        if self.val_split is not None and self.val_shards is not None:
            problems.append("give val_shards or val_split, not both")
        if not 0 < self.val_fraction < 1:
            problems.append(f"val_fraction must be in (0, 1), got {self.val_fraction}")
        unknown = [p for p in self.train_only if p not in PARTS]
        if unknown:
            problems.append(f"train_only: unknown part(s) {unknown}; expected some of {sorted(PARTS)}")
        if self.init is not None and self.student != "default":
            problems.append("init takes the config from the checkpoint: give init or student, not both")
        if self.hidden_teacher is not None and self.init is None:
            problems.append("hidden_teacher needs init (the pruned checkpoint whose refiner it teaches)")
        if not 0 < self.min_lr_ratio <= 1 or not 0 < self.decay_at <= 1 or not 0 < self.decay_factor <= 1:
            problems.append("min_lr_ratio, decay_at and decay_factor must be in (0, 1]")
        if not 0 < self.gamma <= 1:
            problems.append(f"gamma must be in (0, 1], got {self.gamma}")
        if self.train_iters is not None and self.train_iters < 0:
            problems.append("train_iters must be >= 0")
        if self.max_disparity is not None and not self.max_disparity > 0:
            problems.append("max_disparity must be > 0")
        if problems:
            raise ValueError("invalid DistillConfig: " + "; ".join(problems))
        self.augment_config()  # validates the probabilities

    def augment_config(self) -> AugmentConfig:
        return AugmentConfig(crop=self.crop, photometric=self.augment, asymmetric_prob=self.asymmetric_prob,
                             vflip_prob=self.vflip_prob, spatial=self.spatial, scale_log2=tuple(self.scale_log2))

    def to_dict(self) -> dict:
        """JSON-ready (tuples as lists)."""
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @staticmethod
    def from_dict(data: typing.Mapping) -> "DistillConfig":
        return config_from_dict(DistillConfig, data)


def config_from_dict(cls, data: typing.Mapping):
    """``cls(**data)`` for a config dataclass, refusing keys it does not have
    (a typo in a saved config must not be silently dropped)."""
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} key(s) {unknown}")
    return cls(**data)


# --- model ------------------------------------------------------------------------------
def student_config(spec: str) -> StudentConfig:
    """``tiny`` | ``default`` | ``heavy`` | ``tiny-heavy`` | path to a config JSON |
    checkpoint folder (its config.json)."""
    named = {"tiny": StudentConfig.tiny, "default": StudentConfig.default, "heavy": StudentConfig.heavy,
             "tiny-heavy": StudentConfig.tiny_heavy}
    if spec in named:
        return named[spec]()
    path = Path(spec).expanduser()
    if path.is_dir():
        return load_config(path)
    if path.is_file():
        try:
            return StudentConfig.from_json(path.read_text())
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from None
    raise FileNotFoundError(
        f"student config {spec!r}: expected tiny, default, heavy, tiny-heavy, a config JSON or a checkpoint folder"
    )


def init_student(path: str | Path) -> StudentStereo:
    """The student of checkpoint folder ``path``: its config and its weights, loaded
    strictly (:func:`stereo_data_engine.student.checkpoint.load_student`); a mismatch
    is a ``ValueError`` naming every offending tensor with its shapes."""
    path = Path(path).expanduser()
    if not path.is_dir():
        raise FileNotFoundError(f"--init {path}: not a checkpoint folder (config.json + model.safetensors)")
    try:
        return load_student(path)
    except CheckpointError as err:
        raise ValueError(f"--init: {err}") from None


def freeze_parts(student: StudentStereo, train_only: Iterable[str]) -> list[nn.Module]:
    """Freeze every top-level module outside the ``train_only`` parts (:data:`PARTS`);
    returns the frozen modules (to be kept in eval mode: a frozen part's BatchNorm
    statistics must not move either). Empty ``train_only``: nothing is frozen."""
    train_only = tuple(train_only)
    if not train_only:
        return []
    keep = {name for part in train_only for name in PARTS[part]}
    frozen = []
    for name, child in student.named_children():
        if name not in keep:
            child.requires_grad_(False)
            frozen.append(child)
    return frozen


def kept_hidden_channels(init: str | Path, teacher: StudentStereo, student: StudentStereo) -> list[int]:
    """The teacher's hidden channels that the pruned ``init`` checkpoint kept
    (its ``prune.json``), or all of them when the widths agree."""
    hidden, ref_hidden = student.config.refiner.hidden, teacher.config.refiner.hidden
    record = Path(init) / PRUNE_FILE
    if record.is_file():
        kept = json.loads(record.read_text())["kept"]["hidden"]
    elif hidden == ref_hidden:
        kept = list(range(hidden))
    else:
        raise ValueError(f"--hidden-teacher: hidden widths differ ({hidden} vs {ref_hidden}) and {record} is missing")
    if len(kept) != hidden or max(kept) >= ref_hidden:
        raise ValueError(f"{record}: {len(kept)} kept hidden channels for a hidden state of {hidden} "
                         f"(teacher {ref_hidden})")
    return [int(k) for k in kept]


class HiddenStates:
    """Collects a student's hidden state after each refinement step (a forward hook
    on its update block) while in a ``with`` block; ``states``: K tensors (B, hidden, h, w)."""

    def __init__(self, student: StudentStereo) -> None:
        self.student, self.states, self._handle = student, [], None

    def __enter__(self) -> "HiddenStates":
        self.states = []
        self._handle = self.student.update.register_forward_hook(lambda _m, _i, out: self.states.append(out[0]))
        return self

    def __exit__(self, *exc) -> None:
        self._handle.remove()


class HiddenTeacher(nn.Module):
    """The frozen unpruned student: its hidden states, restricted to the channels the
    pruned student kept (``kept``), are the targets of the hidden-state term."""

    def __init__(self, teacher: StudentStereo, kept: Sequence[int]) -> None:
        super().__init__()
        self.teacher = teacher.eval().requires_grad_(False)
        self.register_buffer("kept", torch.as_tensor(list(kept), dtype=torch.long), persistent=False)

    def train(self, mode: bool = True) -> "HiddenTeacher":
        return super().train(False)

    @torch.no_grad()
    def forward(self, left: torch.Tensor, right: torch.Tensor, iters: int | None) -> list[torch.Tensor]:
        with HiddenStates(self.teacher) as hs:
            self.teacher(left, right, iters=iters)
        return [h[:, self.kept] for h in hs.states]


def training_stream(cfg: DistillConfig, holdout: Holdout | None = None
                    ) -> tuple[CuratedShards | MixedStream, list[CuratedShards]]:
    """``(stream, shard_streams)``: the curated shards (without the ``holdout``'s
    held-out samples), or with ``cfg.mix`` / ``cfg.synthetic`` a
    :class:`train.loader.MixedStream` drawing each sample from a mixed-in set with its
    weight and from the curated shards with the rest (same augmentation, crop and seed).
    ``shard_streams``: every shard-backed component, ``cfg.shards``' first."""
    def shards(urls: str, split: Holdout | None = None) -> CuratedShards:
        return CuratedShards(urls, supervision=cfg.supervision, augment=cfg.augment_config(),
                             shuffle_buffer=cfg.shuffle_buffer, seed=cfg.seed, holdout=split)

    curated = shards(cfg.shards, holdout)
    parts: list[StereoStream] = [curated] + [shards(urls) for urls, _ in cfg.mix]
    weights = [w for _, w in cfg.mix]
    if cfg.synthetic:
        parts.append(StereoFolderDataset(cfg.synthetic).stream(augment=cfg.augment_config(), seed=cfg.seed))
        weights.append(cfg.synthetic_weight)
    shard_streams = [p for p in parts if isinstance(p, CuratedShards)]
    if len(parts) == 1:
        return curated, shard_streams
    return MixedStream(parts, [1 - sum(weights), *weights], seed=cfg.seed), shard_streams


def data_record(cfg: DistillConfig, shard_streams: list[CuratedShards], val: CuratedShards | None,
                holdout: Holdout | None, index: FrameIndex) -> dict:
    """What this run trains on (:func:`train.leakage.training_record`): every shard-backed
    component's samples (less the held-out ones), the validation's sources, and the
    record of ``init``'s checkpoint (a fine-tune inherits what its start was trained on)."""
    train_frames: dict = {}
    for part in shard_streams:
        for url, refs in index.of(part.urls).items():
            keep = [r for r in refs if part.holdout is None or part.holdout.keep(r.key, part.held_out)]
            train_frames.setdefault(url, []).extend(keep)
    val_frames = None
    if val is not None:
        val_frames = {url: [r for r in refs if val.holdout is None or val.holdout.keep(r.key, True)]
                      for url, refs in index.of(val.urls).items()}
    record = training_record(train_frames, val_frames, read_record(cfg.init) if cfg.init else None)
    if holdout is not None:
        record["holdout"] = holdout.describe()
    return record


def validation_stream(cfg: DistillConfig, holdout: Holdout | None) -> CuratedShards | None:
    """The held-out samples (``val_shards``, or the ``holdout``'s side of ``shards``), full size."""
    if cfg.val_shards:
        return CuratedShards(cfg.val_shards, supervision=cfg.supervision, augment=AugmentConfig.off(crop=None),
                             shuffle_buffer=0, seed=cfg.seed)
    if holdout is not None:
        return CuratedShards(cfg.shards, supervision=cfg.supervision, augment=AugmentConfig.off(crop=None),
                             shuffle_buffer=0, seed=cfg.seed, holdout=holdout, held_out=True)
    return None


class DistillModule(nn.Module):
    """The trained parameters: the student and, with a feature teacher, the 1×1
    projections of its features (one module, so DDP and the optimizer see both)."""

    def __init__(self, student: StudentStereo, projections: nn.ModuleDict | None = None) -> None:
        super().__init__()
        self.student = student
        self.projections = projections

    def forward(self, left: torch.Tensor, right: torch.Tensor, iters: int | None = None):
        return self.student(left, right, iters=iters, return_features=self.projections is not None)


def set_train_mode(module: nn.Module, frozen: Iterable[nn.Module]) -> None:
    """Train mode, except the ``frozen`` parts (eval: their BatchNorm statistics stay)."""
    module.train()
    for part in frozen:
        part.eval()


# --- schedule, checkpoints, RNG ---------------------------------------------------------
def lr_factor(step: int, cfg: DistillConfig) -> float:
    """Multiplier of ``cfg.lr`` for 0-based ``step`` (module doc)."""
    if step < cfg.warmup_steps:
        return (step + 1) / cfg.warmup_steps
    if cfg.schedule == "step":
        return cfg.decay_factor if step >= cfg.decay_at * cfg.steps else 1.0
    progress = min(1.0, (step - cfg.warmup_steps) / max(1, cfg.steps - 1 - cfg.warmup_steps))
    return cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


def make_optimizer(module: nn.Module, cfg: DistillConfig) -> torch.optim.AdamW:
    decay, no_decay = [], []
    for param in module.parameters():
        if param.requires_grad:
            (decay if param.ndim >= 2 else no_decay).append(param)  # biases and norms: no decay
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=cfg.lr)


def rng_state() -> dict:
    keys = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": {"keys": torch.from_numpy(keys[1].astype(np.int64)), "pos": int(keys[2]),
                  "has_gauss": int(keys[3]), "cached_gaussian": float(keys[4])},
        "python": random.getstate(),
    }


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    if state["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"]))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))


def checkpoint_dir(run: Path) -> Path:
    return run / "checkpoints"


def find_latest_checkpoint(run: str | Path) -> Path | None:
    """The complete checkpoint with the highest step under ``RUN/checkpoints`` (None if none)."""
    root = checkpoint_dir(Path(run))
    found = []
    if root.is_dir():
        for path in root.glob("step-*"):
            if path.suffix == "" and (path / CONFIG_FILE).is_file() and (path / TRAINING_STATE_FILE).is_file():
                try:
                    found.append((int(path.name.removeprefix("step-")), path))
                except ValueError:
                    continue
    return max(found)[1] if found else None


def _save_atomic(student: StudentStereo, final: Path, training_state: dict | None, record: dict | None = None) -> Path:
    tmp = final.with_name(final.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    save_student(student, tmp, training_state)
    if record is not None:
        write_record(tmp, record)  # what it was trained on: `sde eval` reads it (leakage guard)
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)  # a checkpoint directory is complete or absent
    return final


def _prune(run: Path, keep: int) -> None:
    paths = sorted(checkpoint_dir(run).glob("step-*[0-9]"))
    for old in paths[:-keep]:
        shutil.rmtree(old, ignore_errors=True)


def _unwrap(module: nn.Module) -> DistillModule:
    return module.module if isinstance(module, nn.parallel.DistributedDataParallel) else module


def _config_mismatch(saved: dict, current: dict) -> list[str]:
    return sorted(k for k in set(saved) | set(current) if k not in RESUMABLE_CHANGES and saved.get(k) != current.get(k))


# Config fields naming model files; a resume compares what they hold, not where they are.
MODEL_INPUTS = ("init", "hidden_teacher", "feature_teacher", "backbone_weights")


def _digest_files(files: Iterable[Path]) -> str:
    h = hashlib.sha256()
    for file in files:
        h.update(file.name.encode() + b"\0")
        with file.open("rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()


def input_digests(cfg: DistillConfig) -> dict[str, str | None]:
    """SHA-256 of the files behind every :data:`MODEL_INPUTS` field (None where unset or
    absent): a checkpoint folder's config and weights, an ONNX file, a transformers
    folder's config and safetensors, a weights file. Stored in every checkpoint, so a
    resumed run may find its inputs under another path (a copied or moved RUN folder:
    the recipe's fine-tune reads RUN/prune/pruned) but never with other contents."""
    out: dict[str, str | None] = {}
    for name in MODEL_INPUTS:
        spec = getattr(cfg, name)
        if not spec:
            out[name] = None
            continue
        path = Path(spec.split(":", 1)[1] if name == "feature_teacher" and ":" in spec else spec).expanduser()
        if path.is_dir():
            files = sorted(f for f in path.iterdir() if f.is_file() and (f.suffix in (".json", ".safetensors")))
        else:
            files = [path] if path.is_file() else []
        out[name] = _digest_files(files) if files else None
    return out


# --- one step, evaluation ---------------------------------------------------------------
def train_one_step(
    module: nn.Module,
    teacher: FeatureTeacher | None,
    batch: dict,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    scaler: torch.amp.GradScaler | None,
    cfg: DistillConfig,
    device: torch.device,
    amp_dtype: torch.dtype | None = None,
    hidden_teacher: HiddenTeacher | None = None,
) -> dict[str, torch.Tensor]:
    """One optimisation step on a loader batch; returns detached scalar tensors
    (no host sync except the finiteness check of the gradient norm)."""
    raw = _unwrap(module)
    left = batch["left"].to(device, non_blocking=True)
    right = batch["right"].to(device, non_blocking=True)
    target = batch["disparity"].to(device, non_blocking=True)
    max_disp = cfg.max_disparity if cfg.max_disparity is not None else raw.student.config.max_disparity
    valid = batch["valid"].to(device, non_blocking=True) & (target < max_disp)

    autocast = torch.autocast(device.type, dtype=amp_dtype) if amp_dtype is not None else contextlib.nullcontext()
    with autocast:
        with HiddenStates(raw.student) as hidden:
            output = module(left, right, iters=cfg.train_iters)
        if teacher is not None:
            teacher_feats = teacher(pad_to_multiple(torch.cat([left, right], 0))[0])  # both eyes, as the student
            loss_feat = feature_distillation_loss(output.features, teacher_feats, raw.projections)
        else:
            loss_feat = torch.zeros((), device=device)
        if hidden_teacher is not None:
            loss_hidden = hidden_state_loss(hidden.states, hidden_teacher(left, right, cfg.train_iters))
        else:
            loss_hidden = torch.zeros((), device=device)
    init = output.init_disparity.float()
    iterations = [d.float() for d in output.disparities]
    loss_disp = sequence_loss(output._replace(init_disparity=init, disparities=iterations), target, valid, cfg.gamma,
                              init_weight=1.0 if cfg.init_loss else 0.0)
    loss = loss_disp + cfg.feature_weight * loss_feat + cfg.hidden_weight * loss_hidden

    optimizer.zero_grad(set_to_none=True)
    lr = torch.tensor(optimizer.param_groups[0]["lr"])
    params = [p for group in optimizer.param_groups for p in group["params"]]
    if scaler is not None:
        scaler.scale(loss).backward()
        scaler.unscale_(optimizer)
    else:
        loss.backward()
    max_norm = cfg.grad_clip if cfg.grad_clip > 0 else float("inf")
    grad_norm = torch.nn.utils.clip_grad_norm_(params, max_norm)
    finite = bool(torch.isfinite(grad_norm))
    if scaler is not None:
        scaler.step(optimizer)  # skips the update itself on inf/NaN gradients
        scaler.update()
    elif finite:
        optimizer.step()
    scheduler.step()  # also on a skipped update: the schedule stays a function of the step

    final = (iterations[-1] if iterations else init).detach()
    return {
        "loss": loss.detach(),
        "loss_disp": loss_disp.detach(),
        "loss_feat": loss_feat.detach().float(),
        "loss_hidden": loss_hidden.detach().float(),
        "epe": epe(final, target, valid),
        "bad_3": bad_pixel_rate(final, target, valid, 3.0),
        "grad_norm": grad_norm.detach().float(),
        "skipped": torch.tensor(0.0 if finite else 1.0, device=device),
        "lr": lr.to(device),
    }


@torch.no_grad()
def evaluate(student: StudentStereo, batches: Iterable[dict], device: torch.device, iters: int | None = None,
             max_batches: int = 64) -> dict[str, float]:
    """EPE (px) and bad-1 / bad-3 (%) of the final disparity, pooled over every valid
    pixel of ``max_batches`` batches, in eval mode (the model is put back in train mode).
    None when no pixel is valid."""
    was_training = student.training
    student.eval()
    err_sum, count, bad1, bad3 = 0.0, 0, 0, 0
    for batch in islice(batches, max_batches):
        target = batch["disparity"].to(device)
        valid = batch["valid"].to(device)
        pred = student(batch["left"].to(device), batch["right"].to(device), iters=iters).disparity.float()
        err = (pred - target).abs()[valid]
        err_sum += float(err.sum())
        count += int(err.numel())
        bad1 += int((err > 1).sum())
        bad3 += int((err > 3).sum())
    student.train(was_training)
    if not count:
        return {"val_epe": None, "val_bad_1": None, "val_bad_3": None, "val_pixels": 0}
    return {"val_epe": err_sum / count, "val_bad_1": 100 * bad1 / count, "val_bad_3": 100 * bad3 / count,
            "val_pixels": count}


def validation_batches(stream: CuratedShards) -> Iterable[dict]:
    """One pass over every validation shard (no rank split: rank 0 validates alone),
    batches of one full-size sample."""
    for sample, (epoch, _) in stream.reader_samples(Reader(0, 1, 0, 1), (0, 0)):
        if epoch > 0:
            return
        yield {k: v[None] if isinstance(v, torch.Tensor) else [v] for k, v in sample.items()}


# --- the run ----------------------------------------------------------------------------
class _Logger:
    """metrics.jsonl (+ TensorBoard when installed), rank 0 only."""

    def __init__(self, run: Path, resumed_step: int | None) -> None:
        self.path = run / "metrics.jsonl"
        if resumed_step is not None and self.path.is_file():
            # Lines written after the checkpoint we resume from would be duplicated.
            kept = [ln for ln in self.path.read_text().splitlines() if ln.strip() and json.loads(ln)["step"] <= resumed_step]
            self.path.write_text("".join(ln + "\n" for ln in kept))
        elif resumed_step is None:
            self.path.write_text("")
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(run / "tensorboard"))
        except ImportError:  # TensorBoard is optional
            self.tb = None

    def log(self, record: dict) -> None:
        with self.path.open("a") as fh:
            fh.write(json.dumps(record) + "\n")
        if self.tb is not None:
            for key, value in record.items():
                if key != "step" and isinstance(value, (int, float)):
                    self.tb.add_scalar(key, value, record["step"])

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def train(cfg: DistillConfig, on_progress: Callable[[int, dict | None], None] | None = None,
          log: Callable[[str], None] | None = None) -> dict:
    """Run (or resume) a distillation run; returns a summary (run, step, checkpoint,
    student, last metrics, warnings). ``on_progress(step, metrics_or_None)`` is called on rank 0
    once at the start step and after every step (metrics on log steps); ``log`` gets
    rank 0's warnings about the data (:func:`train.leakage.leakage_warnings`) before training."""
    owns_group = not dist.is_initialized()  # a caller's group (sde train recipe) outlives this run
    env, device = init_distributed(cfg.device)
    try:
        return _train(cfg, env, device, on_progress, log)
    finally:
        if owns_group and env.distributed and dist.is_initialized():
            dist.destroy_process_group()


def _train(cfg: DistillConfig, env: DistEnv, device: torch.device, on_progress, log) -> dict:
    run = Path(cfg.out)
    if cfg.deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)
        torch.backends.cudnn.benchmark = False
    elif device.type == "cuda":
        torch.backends.cudnn.benchmark = True  # fixed crop size: the autotuned kernels are reused
    random.seed(cfg.seed)
    np.random.seed(cfg.seed)
    torch.manual_seed(cfg.seed)  # identical initialisation on every rank

    # Inputs first: a bad path fails before anything is built or written.
    index = FrameIndex()  # the shards' frames, read once for the split and the record
    holdout = plan_holdout(expand_shards(cfg.shards), cfg.val_split, cfg.val_fraction, cfg.seed, index) \
        if cfg.val_split else None
    stream, shard_streams = training_stream(cfg, holdout)
    readers = env.world_size * logical_workers(cfg.num_workers)
    for part in shard_streams:
        if len(part.urls) < readers:
            raise ValueError(
                f"{len(part.urls)} shard(s) in {part.urls[0]}... for {readers} readers ({env.world_size} rank(s) x "
                f"{logical_workers(cfg.num_workers)} worker(s)); every reader needs a shard: use fewer --num-workers"
            )
    val_source = validation_stream(cfg, holdout)
    trained_on = data_record(cfg, shard_streams, val_source, holdout, index) if env.is_main else None
    data_warnings = leakage_warnings(trained_on) if trained_on is not None else []
    for line in data_warnings:
        if log is not None:
            log(line)
    teacher = load_feature_teacher(cfg.feature_teacher, str(device)).to(device) if cfg.feature_teacher else None

    if cfg.init:
        student = init_student(cfg.init)
        if cfg.backbone_weights:
            raise ValueError("--backbone-weights and --init both set the backbone's weights: give one")
    else:
        student = StudentStereo(student_config(cfg.student))
        if cfg.backbone_weights:
            load_backbone_weights(student.features.backbone, cfg.backbone_weights)
    hidden_teacher = None
    if cfg.hidden_teacher:
        reference = init_student(cfg.hidden_teacher)
        hidden_teacher = HiddenTeacher(reference, kept_hidden_channels(cfg.init, reference, student)).to(device)
    frozen = freeze_parts(student, cfg.train_only)
    projections = None
    if teacher is not None:
        projections = make_projections(dict(zip((4, 8, 16, 32), student.config.feature_channels)), teacher.channels)
    module: nn.Module = DistillModule(student, projections).to(device)
    set_train_mode(module, frozen)
    optimizer = make_optimizer(module, cfg)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: lr_factor(step, cfg))
    amp_dtype = None
    if cfg.amp and device.type == "cuda":
        amp_dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    scaler = torch.amp.GradScaler("cuda") if amp_dtype == torch.float16 else None

    start_step, data_state = 0, None
    latest = find_latest_checkpoint(run)
    if latest is not None and not cfg.resume:
        raise FileExistsError(f"{run} already holds checkpoints (latest {latest.name}); resume, or choose a new --out")
    digests = input_digests(cfg)
    if latest is not None:
        start_step, data_state = _resume(latest, cfg, env, device, module, optimizer, scheduler, scaler, stream)
    if env.is_main:
        run.mkdir(parents=True, exist_ok=True)
        (run / "run.json").write_text(json.dumps(cfg.to_dict(), indent=1) + "\n")
        write_record(run, trained_on)
    logger = _Logger(run, start_step if latest is not None else None) if env.is_main else None

    if env.distributed:
        # With no refinement iterations the GRU takes no part in the loss.
        module = nn.parallel.DistributedDataParallel(module, device_ids=[device.index] if device.type == "cuda" else None,
                                                     find_unused_parameters=cfg.train_iters == 0 or not cfg.init_loss)
    position = data_state or StreamState(logical_workers(cfg.num_workers))
    batches = iter(make_loader(stream.resume(data_state), cfg.batch_size, cfg.num_workers,
                               pin_memory=device.type == "cuda"))

    def save(step: int) -> Path:
        states = gather_states(position, env)  # every rank takes part
        if not env.is_main:
            return checkpoint_dir(run) / f"step-{step:08d}"
        raw = _unwrap(module)
        state = {
            "format": TRAINING_STATE_FORMAT,
            "step": step,
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "scaler": scaler.state_dict() if scaler is not None else None,
            "projections": raw.projections.state_dict() if raw.projections is not None else None,
            "rng": rng_state(),
            "data": {"fingerprint": stream.fingerprint(), "world_size": env.world_size, "ranks": states},
            "config": cfg.to_dict(),
            "inputs": digests,
        }
        checkpoint_dir(run).mkdir(parents=True, exist_ok=True)
        path = _save_atomic(raw.student, checkpoint_dir(run) / f"step-{step:08d}", state, trained_on)
        _prune(run, cfg.keep_checkpoints)
        return path

    if env.is_main and on_progress is not None:
        on_progress(start_step, None)
    # Per-step metrics averaged over the log interval (and the ranks), on the device
    # until a log step; NaN (a batch without a valid pixel) is left out of the mean.
    sums: dict[str, torch.Tensor] = {}
    counts: dict[str, torch.Tensor] = {}
    interval_steps, interval_start, last, last_ckpt = 0, time.perf_counter(), {}, latest
    for step in range(start_step, cfg.steps):
        batch = next(batches)
        metrics = train_one_step(module, teacher, batch, optimizer, scheduler, scaler, cfg, device, amp_dtype,
                                 hidden_teacher)
        position.update(batch)
        for key, value in metrics.items():
            finite = torch.isfinite(value)
            sums[key] = sums.get(key, 0) + torch.where(finite, value, 0).float()
            counts[key] = counts.get(key, 0) + finite.float()
        interval_steps += 1
        done = step + 1
        record = None
        if done % cfg.log_every == 0 or done == cfg.steps:
            names = sorted(sums)
            totals = torch.stack([torch.stack([sums[k] for k in names]), torch.stack([counts[k] for k in names])])
            if env.distributed:
                dist.all_reduce(totals)
            means = [v if math.isfinite(v) else None for v in (totals[0] / totals[1]).tolist()]  # strict JSON
            elapsed = time.perf_counter() - interval_start
            record = {"step": done, **dict(zip(names, means)),
                      "samples_per_s": interval_steps * cfg.batch_size * env.world_size / max(elapsed, 1e-9)}
            record["skipped"] = round(record["skipped"] * interval_steps * env.world_size)  # a count, not a mean
            sums, counts, interval_steps, interval_start = {}, {}, 0, time.perf_counter()
        if val_source is not None and cfg.val_every and (done % cfg.val_every == 0 or done == cfg.steps) \
                and env.is_main:
            val = evaluate(_unwrap(module).student, validation_batches(val_source), device, cfg.train_iters,
                           cfg.val_samples)
            set_train_mode(_unwrap(module), frozen)  # evaluate() put every part back in train mode
            record = {**(record or {"step": done}), **val}
        if record is not None and env.is_main:
            logger.log(record)
            last = record
        if done % cfg.ckpt_every == 0 or done == cfg.steps:
            last_ckpt = save(done)
        if env.is_main and on_progress is not None:
            on_progress(done, record)

    if latest is not None and start_step >= cfg.steps:
        last_ckpt = latest
    student_dir = run / "student"
    if env.is_main:
        _save_atomic(_unwrap(module).student, student_dir, None, trained_on)
        logger.close()
    if env.distributed:
        # The ranks leave together, and the last collective is one with no
        # Python-owned tensors: gloo's worker threads release a finished
        # work's tensors just after the caller's wait returns, and one that
        # does so while the interpreter finalizes aborts the process
        # ("terminate called without an active exception", exit -6, now and
        # then in two-rank runs without this; CHANGELOG.md, fifth pass).
        dist.barrier()
    del batches  # stops the loader's workers
    return {"run": str(run), "step": cfg.steps, "checkpoint": str(last_ckpt) if last_ckpt else None,
            "student": str(student_dir), "metrics": last, "warnings": data_warnings,
            "holdout": holdout.describe() if holdout is not None else None}


def _resume(path: Path, cfg: DistillConfig, env: DistEnv, device: torch.device, module: DistillModule,
            optimizer, scheduler, scaler, stream: CuratedShards) -> tuple[int, StreamState]:
    state = load_training_state(path)  # on the CPU: RNG states must stay there; the optimizer moves its own
    if state.get("format") != TRAINING_STATE_FORMAT:
        raise ValueError(f"{path}: unknown training-state format {state.get('format')!r}")
    changed = _config_mismatch(state["config"], cfg.to_dict())
    saved_inputs = state.get("inputs")
    if saved_inputs is not None:  # model inputs by content: their paths may have moved with RUN
        digests = input_digests(cfg)
        differ = [k for k in MODEL_INPUTS if saved_inputs.get(k) != digests[k]]
        if differ:
            raise ValueError(f"cannot resume {path}: the files of {differ} differ from those the run was started "
                             "with; use the same inputs or a new --out")
        changed = [k for k in changed if k not in MODEL_INPUTS]
    if changed:
        raise ValueError(
            f"cannot resume {path}: the run was started with different {changed}; "
            "use the same options or a new --out"
        )
    data = state["data"]
    if data["fingerprint"] != stream.fingerprint():
        raise ValueError(f"cannot resume {path}: the shard list differs from the one the run was started with")
    if data["world_size"] != env.world_size:
        raise ValueError(f"cannot resume {path}: saved with {data['world_size']} rank(s), now {env.world_size}")
    loaded = load_student(path)
    if loaded.config != module.student.config:
        raise ValueError(f"cannot resume {path}: its student config differs from --config")
    module.student.load_state_dict(loaded.state_dict())
    if module.projections is not None:
        module.projections.load_state_dict(state["projections"])
    optimizer.load_state_dict(state["optimizer"])
    scheduler.load_state_dict(state["scheduler"])
    if scaler is not None and state["scaler"] is not None:
        scaler.load_state_dict(state["scaler"])
    set_rng_state(state["rng"])
    return int(state["step"]), StreamState.from_dict(data["ranks"][env.rank])
