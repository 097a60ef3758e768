"""Structured pruning of the ConvGRU refiner (Fast-FoundationStereo §3.3).

The refiner here is everything :class:`stereo_data_engine.student.config.RefinerConfig` sizes: the
context network (``model.context``) and the update block (``model.update``).

How (:func:`prune_refiner`):

1. **Importance** — first-order Taylor, ``Σ_batches |w ⊙ ∂L/∂w|`` per weight, with
   ``L = Σ_k γ^(K−k) ‖d_k − d̄‖₁`` through the *full* model over all K refinement
   iterations (so a hidden channel is scored for what it does in every step of the
   recurrence). Summed over every weight a channel owns in its coupled group
   (producers' output slices, consumers' input slices, BN), it is a first-order
   estimate of the loss change when the channel goes. Channels are ranked
   **globally** after dividing each group's scores by the group's mean
   (Torch-Pruning's default normaliser for global ranking; see
   :func:`plan_pruning` for why raw sums are not used).
2. **Coupling** — Torch-Pruning's ``DependencyGraph`` traced on the refiner alone,
   two refinement steps, with the hidden state both input and output of a step:
   the input channels consuming h(k−1) (the GRU's three convolutions, the heads)
   and the output channels producing h(k) (the GRU's convolutions, their context
   biases, the initial state) come out as one group. The refiner's inputs enter
   through explicit 1×1 boundary convolutions: the tracer cannot size a graph
   input inside a ``torch.cat`` (it would then treat the concatenation as
   element-wise and merge the motion features into the hidden group), and the
   boundaries, being ignored layers, keep the motion encoder's input from the
   looked-up volume and the context network's input fixed. The disparity-head and
   upsampling-mask-head output layers are ignored layers too: their outputs keep
   1 and 9·16 channels. Every traced group is checked to be exactly one
   ``RefinerConfig`` width (:data:`WIDTH_ROOTS`), so the pruned model is always
   rebuildable from its config.
3. **Allocation** — remove the ``ratio`` lowest-ranked of all prunable channels,
   then round each width to the nearest multiple of ``round_to`` (at least
   ``round_to``; widths already at or below it stay). Torch-Pruning's own
   high-level pruner is not used for this step: its ``round_to`` rounds kept
   widths *down* (``BasePruner._round_to`` in 1.6), and where that leaves no
   channel ``check_pruning_group`` silently skips the group, which then keeps its
   full width — with small groups and a global ratio both happen. Computing the
   plan here keeps the ratio honest and every width a multiple of ``round_to``.
4. **Rebuild** — the groups are pruned with ``group.prune(idxs)``; the result's
   widths become a new ``RefinerConfig``, a fresh :class:`StudentStereo` is built
   from it and the pruned weights are loaded *strictly* into it. A pruned model is
   therefore an ordinary checkpoint (config + safetensors).

Retraining: the full retrain is ``sde train distill --init PRUNED --train-only refiner
--hidden-teacher REFERENCE --no-init-loss`` (the real trainer: schedule, checkpoints,
resume, AMP, augmentation, DDP; ``sde train recipe`` runs it as its fine-tune stage).
:func:`retrain_refiner` is the short in-process version ``sde train prune`` runs
with ``--retrain-steps``; both minimise
``L = Σ_k γ^(K−k) ‖d_k − d̄‖₁ + λ Σ_k ‖h̄_k[kept] − h_k‖²`` (the initial disparity
excluded), where h_k is the hidden state after step k and h̄_k the unpruned
refiner's. Widths differ, so h̄_k is projected by selecting the kept hidden
channels — the channels the pruned ones were copied from, a fixed projection that
is exact at the start of retraining for the features it keeps.
"""

from __future__ import annotations

import copy
import dataclasses
import itertools
import json
import math
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from stereo_data_engine.student.checkpoint import save_student
from stereo_data_engine.student.config import RefinerConfig
from stereo_data_engine.student.model import StudentStereo

from .losses import hidden_state_loss

# Width field of RefinerConfig -> the convolutions whose *output* channels it counts.
WIDTH_ROOTS: dict[str, tuple[str, ...]] = {
    "hidden": (
        "context.to_hidden", "update.context_z", "update.context_r", "update.context_q",
        "update.gru.convz", "update.gru.convr", "update.gru.convq",
    ),
    "context_mid": ("context.conv1.0",),
    "context": ("context.to_context",),
    "corr_widths.0": ("update.encoder.corr1",),
    "corr_widths.1": ("update.encoder.corr2",),
    "disp_widths.0": ("update.encoder.disp1",),
    "disp_widths.1": ("update.encoder.disp2",),
    "motion": ("update.encoder.out",),
    "disp_head": ("update.disp_head.0",),
    "mask_head": ("update.mask_head.0",),
}
# Recurrence constraint: the heads' outputs (disparity update, upsampling mask) keep their channels.
FIXED_OUTPUTS = ("update.disp_head.2", "update.mask_head.2")
REFINER_MODULES = ("context", "update")

Batch = Mapping[str, torch.Tensor]
Log = Callable[[str], None]


def _import_tp():
    try:
        import torch_pruning as tp
    except ImportError as exc:
        raise ImportError(
            f"pruning needs Torch-Pruning ({exc}); install it with `pip install torch-pruning==1.6.1`"
        ) from exc
    return tp


# --- widths <-> config --------------------------------------------------------------------
def refiner_widths(cfg: RefinerConfig) -> dict[str, int]:
    """The prunable widths of a refiner config, keyed like :data:`WIDTH_ROOTS`."""
    return {
        "hidden": cfg.hidden, "context_mid": cfg.context_mid, "context": cfg.context,
        "corr_widths.0": cfg.corr_widths[0], "corr_widths.1": cfg.corr_widths[1],
        "disp_widths.0": cfg.disp_widths[0], "disp_widths.1": cfg.disp_widths[1],
        "motion": cfg.motion, "disp_head": cfg.disp_head, "mask_head": cfg.mask_head,
    }


def with_widths(cfg: RefinerConfig, widths: Mapping[str, int]) -> RefinerConfig:
    """``cfg`` with the widths of :func:`refiner_widths`'s keys replaced."""
    w = {**refiner_widths(cfg), **widths}
    return dataclasses.replace(
        cfg, hidden=w["hidden"], context_mid=w["context_mid"], context=w["context"],
        corr_widths=(w["corr_widths.0"], w["corr_widths.1"]), disp_widths=(w["disp_widths.0"], w["disp_widths.1"]),
        motion=w["motion"], disp_head=w["disp_head"], mask_head=w["mask_head"],
    )


def module_widths(model: StudentStereo) -> dict[str, int]:
    """Widths read off the modules (after pruning they differ from ``model.config``)."""
    modules = dict(model.named_modules())
    return {field: modules[names[0]].out_channels for field, names in WIDTH_ROOTS.items()}


def refiner_parameters(model: StudentStereo) -> dict[str, nn.Parameter]:
    """The refiner's parameters by their model-level names (``context.*``, ``update.*``)."""
    return {n: p for n, p in model.named_parameters() if n.split(".")[0] in REFINER_MODULES}


def count_parameters(model: StudentStereo, refiner_only: bool = True) -> int:
    params = refiner_parameters(model).values() if refiner_only else model.parameters()
    return sum(p.numel() for p in params)


# --- dependency graph -----------------------------------------------------------------------
class RefinerTrace(nn.Module):
    """The refiner alone, for tracing: ``(feature, corr, disparity) -> outputs of
    ``steps`` refinement steps``.

    ``feature`` (B, c4, H, W) is the left 1/4 feature, ``corr`` (B, corr_channels, H, W)
    the looked-up volume, ``disparity`` (B, 1, H, W). Each enters through a 1×1
    boundary convolution (see the module doc); the hidden state of step k is the
    input of step k+1, as in the model.
    """

    def __init__(self, model: StudentStereo, steps: int = 2) -> None:
        super().__init__()
        self.context, self.update, self.steps = model.context, model.update, steps
        c4 = model.config.feature_channels[0]
        self.boundary_feature = nn.Conv2d(c4, c4, 1)
        self.boundary_corr = nn.Conv2d(model.corr_channels, model.corr_channels, 1)
        self.boundary_disparity = nn.Conv2d(1, 1, 1)

    def boundaries(self) -> list[nn.Module]:
        return [self.boundary_feature, self.boundary_corr, self.boundary_disparity]

    def forward(self, feature, corr, disparity):
        feature, corr = self.boundary_feature(feature), self.boundary_corr(corr)
        disparity = self.boundary_disparity(disparity)
        h, context = self.context(feature)
        gates = self.update.context_gates(context)
        outputs = [self.update.mask(h)]
        for _ in range(self.steps):
            h, delta, mask = self.update(h, gates, corr, disparity)
            outputs += [delta, mask]
        return outputs

    def example_inputs(self, size: tuple[int, int] = (8, 8)) -> tuple[torch.Tensor, ...]:
        p = next(self.update.parameters())
        kw = {"device": p.device, "dtype": p.dtype}
        return (torch.randn(1, self.boundary_feature.in_channels, *size, **kw),
                torch.randn(1, self.boundary_corr.in_channels, *size, **kw),
                torch.rand(1, 1, *size, **kw))


def refiner_groups(model: StudentStereo, steps: int = 2):
    """Trace ``model``'s refiner (in place: the groups act on ``model``'s modules) and
    return ``(graph, {width field: pruning group}, {module: name})``; names are
    model-level (``update.gru.convz``).

    Raises ``RuntimeError`` if a traced group is not exactly one ``RefinerConfig``
    width (a pruning that no config could rebuild), or a width has no group.
    """
    tp = _import_tp()
    trace = RefinerTrace(model, steps)
    names = {m: n for n, m in trace.named_modules()}
    graph = tp.DependencyGraph().build_dependency(
        trace, example_inputs=trace.example_inputs(),
        output_transform=lambda outs: sum(o.sum() for o in outs), verbose=False,
    )
    modules = dict(trace.named_modules())
    ignored = [modules[n] for n in FIXED_OUTPUTS] + trace.boundaries()
    roots = {frozenset(v): k for k, v in WIDTH_ROOTS.items()}
    groups = {}
    for group in graph.get_all_groups(ignored_layers=ignored, root_module_types=[nn.Conv2d]):
        producers = frozenset(
            names[dep.target.module] for dep, _ in group
            if isinstance(dep.target.module, nn.Conv2d) and graph.is_out_channel_pruning_fn(dep.handler)
        )
        field = roots.get(producers)
        if field is None:
            raise RuntimeError(
                f"the dependency graph couples the outputs of {sorted(producers)}, which is no single "
                f"RefinerConfig width; the refiner's structure changed and WIDTH_ROOTS needs updating"
            )
        groups[field] = group
    missing = sorted(set(WIDTH_ROOTS) - set(groups))
    if missing:
        raise RuntimeError(f"no prunable group found for the width(s) {missing}")
    return graph, groups, names


def _group_channel_scores(group, names: Mapping[nn.Module, str], scores: Mapping[str, torch.Tensor],
                          graph, width: int) -> torch.Tensor:
    """Per-channel sum of weight scores over every slice the channel owns in ``group``."""
    tp = _import_tp()
    out = torch.zeros(width, dtype=torch.float64)
    seen = set()
    for i, (dep, idxs) in enumerate(group):
        module = dep.target.module
        if not isinstance(module, (nn.Conv2d, nn.BatchNorm2d)) or module not in names:
            continue
        is_out = graph.is_out_channel_pruning_fn(dep.handler)
        key = (names[module], is_out)
        if key in seen:
            continue
        seen.add(key)
        name = names[module]
        idx = torch.as_tensor(list(idxs), dtype=torch.long)
        root = torch.as_tensor(list(group[i].root_idxs), dtype=torch.long)
        w = scores[f"{name}.weight"].double()
        b = scores.get(f"{name}.bias")
        if isinstance(module, nn.BatchNorm2d):
            s = w[idx] + (b.double()[idx] if b is not None else 0.0)
        elif is_out:
            s = w[idx].flatten(1).sum(1) + (b.double()[idx] if b is not None else 0.0)
        elif dep.handler is tp.prune_conv_in_channels:
            s = w[:, idx].transpose(0, 1).flatten(1).sum(1)
        else:
            continue
        out.index_add_(0, root, s)
    return out


# --- importance -----------------------------------------------------------------------------
def _freeze_bn(model: nn.Module) -> None:
    for m in model.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.eval()


def _masked_l1(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean |pred − target| over the valid pixels of the batch; 0 (with a graph) if none."""
    err = torch.where(valid, (pred - torch.where(valid, target, torch.zeros_like(target))).abs(),
                      torch.zeros_like(pred))
    return err.sum() / valid.sum().clamp(min=1)


def iteration_loss(disparities: Sequence[torch.Tensor], target: torch.Tensor, valid: torch.Tensor,
                   gamma: float = 0.9) -> torch.Tensor:
    """``Σ_k γ^(K−k) ‖d_k − d̄‖₁`` over the refinement outputs only (no initial-disparity term)."""
    if not disparities:
        raise ValueError("need at least one refinement iteration")
    k_total = len(disparities)
    return sum(gamma ** (k_total - k) * _masked_l1(d, target, valid) for k, d in enumerate(disparities, start=1))


def taylor_importance(model: StudentStereo, batches: Sequence[Batch], *, iters: int | None = None,
                      gamma: float = 0.9) -> dict[str, torch.Tensor]:
    """Accumulated first-order Taylor scores ``Σ_batches |w ⊙ ∂L/∂w|`` of every refiner weight.

    The gradient of :func:`iteration_loss` goes through the full model and all ``iters``
    refinement iterations. Per batch then summed (not the gradient summed first),
    so gradients of opposite sign on different batches do not cancel. Runs with every
    BatchNorm in eval mode (a measurement must not move the statistics) and does not
    touch ``.grad``. Returns name -> tensor shaped like the parameter (CPU, float64).
    """
    if not batches:
        raise ValueError("importance needs at least one batch")
    params = refiner_parameters(model)
    device = next(model.parameters()).device
    flags = {n: p.requires_grad for n, p in model.named_parameters()}
    was_training = model.training
    scores = {n: torch.zeros(p.shape, dtype=torch.float64) for n, p in params.items()}
    try:
        for n, p in model.named_parameters():
            p.requires_grad_(n in params)  # no gradient work outside the refiner
        model.train()  # un-clamped outputs: the gradient of a negative prediction survives
        _freeze_bn(model)
        for batch in batches:
            b = {k: batch[k].to(device) for k in ("left", "right", "disparity", "valid")}
            out = model(b["left"], b["right"], iters=iters)
            loss = iteration_loss(out.disparities, b["disparity"], b["valid"], gamma)
            grads = torch.autograd.grad(loss, list(params.values()), allow_unused=True)
            for (n, p), g in zip(params.items(), grads):
                if g is not None:
                    scores[n] += (p.detach() * g).abs().double().cpu()
    finally:
        for n, p in model.named_parameters():
            p.requires_grad_(flags[n])
        model.train(was_training)
    return scores


def channel_importance(model: StudentStereo, scores: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Per-channel importance of every prunable width: field -> (width,) float64."""
    graph, groups, names = refiner_groups(copy.deepcopy(model))
    widths = module_widths(model)
    return {f: _group_channel_scores(groups[f], names, scores, graph, widths[f]) for f in WIDTH_ROOTS}


# --- allocation and pruning -----------------------------------------------------------------
def _round_width(keep: int, width: int, round_to: int) -> int:
    if width <= round_to:
        return width  # cannot be rounded without emptying it
    rounded = round_to * math.floor(keep / round_to + 0.5)  # nearest multiple, ties up
    return int(min(width, max(round_to, rounded)))


def plan_pruning(channel_scores: Mapping[str, torch.Tensor], ratio: float = 0.6, round_to: int = 8, *,
                 normalize: bool = True) -> dict[str, list[int]]:
    """Kept channel indices per width: global ranking, then rounding (module doc, step 3).

    Args:
        channel_scores: field -> (width,) importance.
        ratio: fraction of *all* prunable channels to remove, in [0, 1).
        round_to: widths become multiples of this (>= 1).
        normalize: rank ``score / mean(score of its group)`` (Torch-Pruning's "mean"
            normaliser for global ranking). Raw sums favour groups with many coupled
            layers — the hidden state spans 12 weight slices, a head 2 — and then
            collapse small groups to a channel or two; normalised, a channel is
            ranked against its own group and the global threshold still decides how
            much each group loses.
    Returns:
        field -> sorted indices of the kept channels.
    """
    if not 0.0 <= ratio < 1.0:
        raise ValueError(f"ratio must be in [0, 1), got {ratio}")
    if round_to < 1:
        raise ValueError(f"round_to must be >= 1, got {round_to}")
    fields = list(channel_scores)

    def ranked(f: str) -> torch.Tensor:
        s = channel_scores[f].double()
        return s / s.mean().clamp(min=1e-30) if normalize else s

    flat = torch.cat([ranked(f) for f in fields])
    owner = torch.cat([torch.full((len(channel_scores[f]),), i) for i, f in enumerate(fields)])
    n_remove = round(ratio * len(flat))
    # Stable sort: equal scores are removed in a fixed order (deterministic plans).
    order = torch.sort(flat, stable=True).indices
    removed = torch.bincount(owner[order[:n_remove]], minlength=len(fields))
    kept = {}
    for i, f in enumerate(fields):
        scores = channel_scores[f]
        width = len(scores)
        keep = _round_width(width - int(removed[i]), width, round_to)
        top = torch.sort(scores.double(), descending=True, stable=True).indices[:keep]
        kept[f] = sorted(int(j) for j in top)
    return kept


def apply_pruning(model: StudentStereo, kept: Mapping[str, Sequence[int]]) -> StudentStereo:
    """A new model whose refiner keeps exactly the channels ``kept`` (field -> indices);
    built from its own (narrower) config, the weights of the kept channels copied in."""
    work = copy.deepcopy(model).cpu()
    graph, groups, _ = refiner_groups(work)
    widths = module_widths(work)
    for field, group in groups.items():
        keep = {int(i) for i in kept.get(field, range(widths[field]))}
        if not keep or not keep <= set(range(widths[field])):
            raise ValueError(f"{field}: kept indices must be a non-empty subset of 0..{widths[field] - 1}")
        drop = [i for i in range(widths[field]) if i not in keep]
        if drop:
            root = group[0].dep.target.module
            graph.get_pruning_group(root, group[0].dep.handler, drop).prune()
    config = dataclasses.replace(work.config, refiner=with_widths(work.config.refiner, module_widths(work)))
    rebuilt = StudentStereo(config)
    # Strict: every tensor of the pruned modules must have the shape the config implies.
    rebuilt.load_state_dict(work.state_dict(), strict=True)
    device = next(model.parameters()).device
    return rebuilt.to(device).train(model.training)


@dataclass(frozen=True)
class PruneResult:
    model: StudentStereo
    kept: dict[str, list[int]]  # field -> original indices of the kept channels
    widths_before: dict[str, int]
    widths_after: dict[str, int]
    params_before: int  # refiner parameters
    params_after: int
    ratio: float
    round_to: int

    @property
    def channels_removed_fraction(self) -> float:
        before, after = sum(self.widths_before.values()), sum(self.widths_after.values())
        return 1.0 - after / before

    def as_dict(self) -> dict:
        return {
            "ratio": self.ratio, "round_to": self.round_to,
            "channels_removed_fraction": self.channels_removed_fraction,
            "widths_before": self.widths_before, "widths_after": self.widths_after,
            "refiner_params_before": self.params_before, "refiner_params_after": self.params_after,
            "kept": self.kept,
        }


def prune_refiner(model: StudentStereo, batches: Sequence[Batch], *, ratio: float = 0.6, round_to: int = 8,
                  iters: int | None = None, gamma: float = 0.9) -> PruneResult:
    """Importance on ``batches``, global plan, pruning and rebuild (module doc). ``model`` is unchanged."""
    scores = taylor_importance(model, batches, iters=iters, gamma=gamma)
    kept = plan_pruning(channel_importance(model, scores), ratio, round_to)
    pruned = apply_pruning(model, kept)
    return PruneResult(
        model=pruned, kept=kept, widths_before=module_widths(model), widths_after=module_widths(pruned),
        params_before=count_parameters(model), params_after=count_parameters(pruned), ratio=ratio, round_to=round_to,
    )


PRUNE_FILE = "prune.json"


def save_pruned(result: PruneResult, path: str | Path, extra: Mapping | None = None) -> Path:
    """An ordinary student checkpoint (config with the new widths + weights) plus ``prune.json``."""
    path = save_student(result.model, path)
    (Path(path) / PRUNE_FILE).write_text(json.dumps({**result.as_dict(), **(extra or {})}, indent=2) + "\n")
    return Path(path)


# --- retraining -----------------------------------------------------------------------------
class _HiddenStates:
    """Collects the hidden state after each refinement step (forward hook on the update block)."""

    def __init__(self, model: StudentStereo) -> None:
        self.states: list[torch.Tensor] = []
        self._handle = model.update.register_forward_hook(lambda _m, _i, out: self.states.append(out[0]))

    def remove(self) -> None:
        self._handle.remove()


@dataclass(frozen=True)
class RetrainResult:
    losses: tuple[float, ...]  # per step
    initial_loss: float  # mean over the batches before retraining (no update)
    final_loss: float  # the same after


def retrain_loss(model: StudentStereo, reference: StudentStereo, batch: Batch, kept_hidden: torch.Tensor, *,
                 gamma: float = 0.9, lam: float = 0.1, iters: int | None = None) -> torch.Tensor:
    """``Σ_k γ^(K−k) ‖d_k − d̄‖₁ + λ Σ_k ‖h̄_k[:, kept] − h_k‖²`` for one batch (squared norms
    over channels, averaged over pixels: :func:`train.losses.hidden_state_loss`).

    ``d_k`` (B, 1, H, W) are ``model``'s refinement outputs, ``h_k`` (B, hidden', H/4, W/4)
    its hidden states; ``h̄_k`` (B, hidden, H/4, W/4) the reference's, without gradient.
    """
    with torch.no_grad():
        ref_states = _HiddenStates(reference)
        try:
            reference(batch["left"], batch["right"], iters=iters)
        finally:
            ref_states.remove()
    states = _HiddenStates(model)
    try:
        out = model(batch["left"], batch["right"], iters=iters)
    finally:
        states.remove()
    if len(states.states) != len(ref_states.states):
        raise RuntimeError("the model and the reference ran a different number of refinement steps")
    loss = iteration_loss(out.disparities, batch["disparity"], batch["valid"], gamma)
    feature = hidden_state_loss(states.states, [h_ref[:, kept_hidden] for h_ref in ref_states.states])
    return loss + lam * feature


def _draw(batches: Iterable[Batch]) -> Iterator[Batch]:
    """Cycle a fixed list; draw from an (infinite) stream such as a loader."""
    if isinstance(batches, Sequence):
        if not batches:
            raise ValueError("retraining needs at least one batch")
        return itertools.cycle(batches)
    return iter(batches)


def retrain_refiner(
    model: StudentStereo,
    reference: StudentStereo,
    batches: Iterable[Batch],
    steps: int,
    *,
    kept_hidden: Sequence[int] | None = None,
    eval_batches: Sequence[Batch] | None = None,
    lr: float = 1e-4,
    gamma: float = 0.9,
    lam: float = 0.1,
    iters: int | None = None,
    log: Log | None = None,
) -> RetrainResult:
    """Retrain only ``model``'s refiner with :func:`retrain_loss` (in place).

    Everything else is frozen; every BatchNorm keeps its statistics (batches here are
    small, and the only refiner BN sits in the context network). ``reference`` is the
    unpruned model (frozen, for h̄). ``kept_hidden`` maps the pruned hidden channels to
    the reference's (:attr:`PruneResult.kept` ``["hidden"]``); needed when widths differ.

    ``batches``: a list (cycled) or a stream (drawn from, e.g. a loader). The initial
    and final loss are means over ``eval_batches`` (default: ``batches`` if it is a
    list; NaN when there is nothing fixed to evaluate on).
    """
    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    if eval_batches is None and isinstance(batches, Sequence):
        eval_batches = batches
    device = next(model.parameters()).device
    hidden, ref_hidden = model.config.refiner.hidden, reference.config.refiner.hidden
    if kept_hidden is None:
        if hidden != ref_hidden:
            raise ValueError(f"hidden widths differ ({hidden} vs {ref_hidden}): pass kept_hidden")
        kept_hidden = range(hidden)
    kept = torch.as_tensor(list(kept_hidden), dtype=torch.long, device=device)
    if len(kept) != hidden:
        raise ValueError(f"kept_hidden has {len(kept)} channels, the model's hidden state {hidden}")
    reference = reference.to(device).eval()
    for p in reference.parameters():
        p.requires_grad_(False)
    params = refiner_parameters(model)
    for n, p in model.named_parameters():
        p.requires_grad_(n in params)
    optimizer = torch.optim.AdamW(params.values(), lr=lr, weight_decay=1e-4)

    def run(batch, grad: bool) -> torch.Tensor:
        b = {k: batch[k].to(device) for k in ("left", "right", "disparity", "valid")}
        with torch.set_grad_enabled(grad):
            return retrain_loss(model, reference, b, kept, gamma=gamma, lam=lam, iters=iters)

    def mean_loss() -> float:
        if not eval_batches:
            return float("nan")
        return float(sum(float(run(b, False)) for b in eval_batches) / len(eval_batches))

    model.train()  # un-clamped outputs during training
    _freeze_bn(model)
    source = _draw(batches)
    try:
        initial = mean_loss()
        losses = []
        for step in range(steps):
            try:
                batch = next(source)
            except StopIteration:
                raise ValueError(f"the batches ran out after {step} of {steps} steps") from None
            loss = run(batch, True)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params.values(), 1.0)
            optimizer.step()
            losses.append(float(loss.detach()))
            if log is not None and (step + 1) % max(1, steps // 10) == 0:
                log(f"retrain step {step + 1}/{steps}: loss {losses[-1]:.4f}")
        final = mean_loss()
    finally:
        for p in model.parameters():
            p.requires_grad_(True)
        model.eval()
    return RetrainResult(tuple(losses), initial, final)


__all__ = [
    "FIXED_OUTPUTS",
    "PRUNE_FILE",
    "WIDTH_ROOTS",
    "PruneResult",
    "RefinerTrace",
    "RetrainResult",
    "apply_pruning",
    "channel_importance",
    "count_parameters",
    "iteration_loss",
    "module_widths",
    "plan_pruning",
    "prune_refiner",
    "refiner_groups",
    "refiner_parameters",
    "refiner_widths",
    "retrain_loss",
    "retrain_refiner",
    "save_pruned",
    "taylor_importance",
    "with_widths",
]
