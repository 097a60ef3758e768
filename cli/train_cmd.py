"""``sde train``: the command group of the student's training stages.

Thin: options map onto :class:`train.distill.DistillConfig` and
:func:`train.distill.train` does the work.

Mounted by the main app as ``app.add_typer(train_app, name="train")``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import List, Optional, Tuple

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from cli.console import console, fail

train_app = typer.Typer(
    help="Train the real-time stereo student on curated shards: distill, search, prune, recipe (the whole chain).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@train_app.callback()
def _train_group() -> None:
    """Train the real-time stereo student on curated shards."""
    # A callback keeps ``train`` a command group even with a single stage in it.


@train_app.command()
def distill(
    shards: str = typer.Option(..., "--shards", help="Curated shards: a brace pattern (OUT/shard-{000000..000099}.tar), a glob, a curation folder, or URLs joined by '::'."),
    out: Path = typer.Option(..., "--out", "-o", help="Run folder: run.json, metrics.jsonl, checkpoints/, student/."),
    feature_teacher: Optional[str] = typer.Option(None, "--feature-teacher", help="Features distilled into the student's (the method: the stereo teacher's own): torch:CKPT, a stereo model in the student checkpoint format; onnx:FILE, an ONNX stereo teacher (inputs left, right) with extra outputs features_4, features_8, features_16, features_32 (any of them; the left image's features at that stride); or hf:DIR, a local Depth Anything V2 transformers folder (fallback; never downloaded)."),
    feature_weight: float = typer.Option(1.0, "--feature-weight", help="lambda of the feature term: MSE (mean over every element) summed over the teacher's strides. The paper gives no value; the default comes from a tiny CPU sweep (benchmarks/bench_feature_weight.py, docs/training-recipe.md)."),
    config: str = typer.Option("default", "--config", help="Student: tiny, default (EdgeNeXt-small), heavy (default with the heavy teacher-like cost filter, the search reference), tiny-heavy, a config JSON, or a checkpoint folder whose config only is used (weights re-initialised; see --init)."),
    init: Optional[Path] = typer.Option(None, "--init", help="Start from this checkpoint folder's config AND weights (strict: a name or shape mismatch lists the tensors). Unlike --resume, a new run: fresh optimizer and schedule."),
    train_only: Optional[List[str]] = typer.Option(None, "--train-only", help="Train only these parts (repeatable): features, volume, cost_filter, refiner; the rest is frozen, BatchNorm statistics included."),
    hidden_teacher: Optional[Path] = typer.Option(None, "--hidden-teacher", help="Unpruned checkpoint whose refiner hidden states the --init (pruned) student matches on the kept channels (pruning retrain)."),
    hidden_weight: float = typer.Option(0.1, "--hidden-weight", help="lambda of the hidden-state term, sum over iterations of squared channel norms (the method: 0.1)."),
    init_loss: bool = typer.Option(True, "--init-loss/--no-init-loss", help="Supervise the initial (soft-argmin) disparity; the method's pruning retrain leaves it out."),
    gamma: float = typer.Option(0.9, "--gamma", help="Iteration weight decay: iteration k of K weighs gamma^(K-k) (the method: 0.9)."),
    mix: Optional[List[str]] = typer.Option(None, "--mix", help="Other shards mixed in, as SHARDS=WEIGHT (repeatable; e.g. an `sde import fsd` folder=0.3): each sample comes from that set with probability WEIGHT, from --shards with the rest (the weights, with --synthetic-weight, sum to < 1)."),
    synthetic: Optional[Path] = typer.Option(None, "--synthetic", help="Folder of ground-truth pairs (left/, right/, disparity/) mixed with the curated pseudo-labels."),
    synthetic_weight: float = typer.Option(0.5, "--synthetic-weight", help="Probability that a sample comes from --synthetic rather than the shards, in (0, 1)."),
    backbone_weights: Optional[Path] = typer.Option(None, "--backbone-weights", help="Local timm backbone weights (.safetensors or weights-only .pt/.pth)."),
    steps: int = typer.Option(100_000, "--steps", help="Optimisation steps of the whole run (a resume must keep the same value: it sets the schedule)."),
    batch_size: int = typer.Option(8, "--batch-size", "-b", help="Samples per step and per GPU."),
    crop: Tuple[int, int] = typer.Option((320, 736), "--crop", help="Training crop H W (smaller images are padded, the padding unsupervised)."),
    iters: Optional[int] = typer.Option(None, "--iters", help="Refinement iterations in training (default: the student config's)."),
    max_disparity: Optional[float] = typer.Option(None, "--max-disparity", help="Targets at or above this (px) are not supervised (default: the student's max disparity)."),
    lr: float = typer.Option(1e-4, "--lr", help="Peak AdamW learning rate."),
    weight_decay: float = typer.Option(1e-5, "--weight-decay", help="AdamW weight decay (not applied to biases and norms)."),
    schedule: str = typer.Option("cosine", "--schedule", help="After warm-up: cosine (to --min-lr-ratio x lr) or step (x0.1 at 80%, the teacher recipe)."),
    warmup_steps: int = typer.Option(500, "--warmup-steps", help="Linear warm-up steps."),
    min_lr_ratio: float = typer.Option(0.01, "--min-lr-ratio", help="Final learning rate of the cosine schedule, as a fraction of --lr."),
    grad_clip: float = typer.Option(1.0, "--grad-clip", help="Clip the gradient norm to this (0 = off)."),
    amp: bool = typer.Option(True, "--amp/--no-amp", help="Mixed precision on CUDA (bf16, or fp16 with loss scaling); ignored on CPU."),
    augment: bool = typer.Option(True, "--augment/--no-augment", help="Photometric augmentation (brightness, contrast, saturation, hue, gamma)."),
    spatial: bool = typer.Option(True, "--spatial/--no-spatial", help="Spatial augmentation of the method: random scale and x-stretch (labels scaled exactly), sub-pixel vertical jitter of the right view (<= 1 px), occlusion erasing in the right view."),
    scale_log2: Tuple[float, float] = typer.Option((-0.2, 0.4), "--scale-log2", help="Range of the random scale as log2 factors (LOW HIGH; -0.2 0.4 = x0.87 to x1.32)."),
    asymmetric_prob: float = typer.Option(0.2, "--asymmetric-prob", help="Probability that the right eye gets its own photometric factors."),
    vflip_prob: float = typer.Option(0.0, "--vflip-prob", help="Probability of flipping both eyes upside down (geometry-exact; there are no horizontal flips)."),
    consistency: bool = typer.Option(True, "--consistency/--no-consistency", help="Supervise only normal-consistent pixels where the sample's normal check ran."),
    lr_check: bool = typer.Option(True, "--lr-check/--no-lr-check", help="Supervise only left-right-consistent pixels where the teacher ran that check."),
    sky: bool = typer.Option(True, "--sky/--no-sky", help="Supervise sky as zero disparity (else leave it unsupervised)."),
    shuffle_buffer: int = typer.Option(256, "--shuffle-buffer", help="Samples in each reader's shuffle buffer (0 = off)."),
    num_workers: int = typer.Option(4, "--num-workers", "-j", help="DataLoader workers per GPU; needs at least GPUs x workers shards."),
    ckpt_every: int = typer.Option(5000, "--ckpt-every", help="Write a checkpoint every N steps (and at the end)."),
    keep_checkpoints: int = typer.Option(3, "--keep-checkpoints", help="Keep the newest N checkpoints."),
    log_every: int = typer.Option(50, "--log-every", help="Append averaged metrics to metrics.jsonl every N steps."),
    val_shards: Optional[str] = typer.Option(None, "--val-shards", help="Validation shards (same syntax as --shards), evaluated at full size."),
    val_split: Optional[str] = typer.Option(None, "--val-split", help="Instead of --val-shards, hold out whole sources (source: videos, folders, imported scenes) or shots (shot) of --shards for validation; never trained on."),
    val_fraction: float = typer.Option(0.1, "--val-fraction", help="Fraction of the sources (or shots) --val-split holds out, in (0, 1); at least one."),
    val_every: int = typer.Option(0, "--val-every", help="Validate every N steps (0 = never)."),
    val_samples: int = typer.Option(64, "--val-samples", help="At most this many validation samples per evaluation."),
    seed: int = typer.Option(0, "--seed", help="Seed of the initialisation, the data order and the augmentation."),
    device: str = typer.Option("auto", "--device", help="auto, cpu, cuda or cuda:N (under torchrun each rank takes cuda:LOCAL_RANK)."),
    deterministic: bool = typer.Option(False, "--deterministic", help="Deterministic kernels (slower); makes CUDA resumes bit-exact too."),
    resume: bool = typer.Option(True, "--resume/--no-resume", help="Continue the run in OUT from its newest checkpoint (weights, optimizer, schedule, data position); --no-resume refuses an OUT that has checkpoints. Not --init, which starts a new run from weights."),
    as_json: bool = typer.Option(False, "--json", help="Print the run summary as JSON on stdout."),
) -> None:
    """Distil the student from curated pseudo-labels (and optionally Depth Anything V2 features).

    Multi-GPU: torchrun --nproc-per-node N $(which sde) train distill ...
    Exit code 2 for unusable options or inputs."""
    from train.distill import DistillConfig, train
    from train.loader import SupervisionConfig

    try:
        cfg = DistillConfig(
            shards=shards, out=str(out), student=config, feature_teacher=feature_teacher, feature_weight=feature_weight,
            init=str(init) if init else None, train_only=tuple(train_only or ()),
            hidden_teacher=str(hidden_teacher) if hidden_teacher else None, hidden_weight=hidden_weight,
            init_loss=init_loss, gamma=gamma, mix=parse_mix(mix), synthetic=str(synthetic) if synthetic else None,
            synthetic_weight=synthetic_weight,
            backbone_weights=str(backbone_weights) if backbone_weights else None, steps=steps, batch_size=batch_size,
            crop=tuple(crop), train_iters=iters, max_disparity=max_disparity, lr=lr, weight_decay=weight_decay,
            schedule=schedule, warmup_steps=warmup_steps, min_lr_ratio=min_lr_ratio, grad_clip=grad_clip, amp=amp,
            augment=augment, spatial=spatial, scale_log2=tuple(scale_log2), asymmetric_prob=asymmetric_prob, vflip_prob=vflip_prob,
            supervision=SupervisionConfig(use_consistency=consistency, use_lr=lr_check, supervise_sky=sky),
            shuffle_buffer=shuffle_buffer, num_workers=num_workers, ckpt_every=ckpt_every,
            keep_checkpoints=keep_checkpoints, log_every=log_every, val_shards=val_shards, val_split=val_split,
            val_fraction=val_fraction, val_every=val_every,
            val_samples=val_samples, seed=seed, device=device, deterministic=deterministic, resume=resume,
        )
    except ValueError as exc:
        fail(str(exc))

    progress = Progress(
        TextColumn("[bold]distill"), BarColumn(), MofNCompleteColumn(), TextColumn("steps"),
        TextColumn("loss {task.fields[loss]}  EPE {task.fields[epe]} px  {task.fields[rate]} samples/s"),
        TimeElapsedColumn(), TimeRemainingColumn(), console=console, disable=not console.is_terminal,
    )
    task = progress.add_task("distill", total=cfg.steps, loss="-", epe="-", rate="-")

    def on_progress(step: int, metrics: dict | None) -> None:
        if metrics is None or "loss" not in metrics:
            progress.update(task, completed=step)
            return
        def fmt(key: str, spec: str) -> str:
            return "-" if metrics.get(key) is None else format(metrics[key], spec)

        fields = {"loss": fmt("loss", ".3f"), "epe": fmt("epe", ".2f"), "rate": fmt("samples_per_s", ".1f")}
        progress.update(task, completed=step, **fields)
        if not console.is_terminal:  # logs of batch jobs get one line per log step instead of a bar
            console.print(f"step {step}/{cfg.steps}  loss {fields['loss']}  EPE {fields['epe']} px  "
                          f"{fields['rate']} samples/s", highlight=False)

    try:
        with progress:
            summary = train(cfg, on_progress=on_progress, log=lambda m: console.print(
                m, highlight=False, markup=False, style="bold yellow"))
    except (ValueError, FileNotFoundError, FileExistsError, ImportError) as exc:
        fail(str(exc))
    if as_json:
        sys.stdout.write(json.dumps(summary, indent=1) + "\n")
    else:
        console.print(f"done: {summary['step']} steps; student → {summary['student']}", highlight=False)


def parse_mix(values: Optional[List[str]]) -> tuple[tuple[str, float], ...]:
    """``--mix SHARDS=WEIGHT`` values -> ``((shards, weight), ...)`` (the last ``=`` splits)."""
    out = []
    for value in values or ():
        urls, sep, weight = value.rpartition("=")
        try:
            out.append((urls, float(weight)))
        except ValueError:
            sep = ""
        if not sep or not urls:
            raise ValueError(f"--mix {value!r}: expected SHARDS=WEIGHT, e.g. /data/fsd-shards=0.3")
    return tuple(out)


@train_app.command()
def recipe(
    shards: str = typer.Option(..., "--shards", help="Curated shards (same syntax as distill). The last tenth is held out unless --val-shards or --val-split is given."),
    out: Path = typer.Option(..., "--out", "-o", help="Run folder: recipe.json, distill/, search/, tune/, prune/, finetune/, export/student.onnx, summary.json. Re-running resumes at the first unfinished stage."),
    val_shards: Optional[str] = typer.Option(None, "--val-shards", help="Held-out shards for the search's delta-error and every stage's EPE; must not overlap --shards."),
    val_split: str = typer.Option("shards", "--val-split", help="What is held out of --shards when --val-shards is not given: shards (the last tenth), source (whole videos, folders, imported scenes) or shot (whole shots)."),
    val_fraction: float = typer.Option(0.1, "--val-fraction", help="Fraction of the sources or shots --val-split source|shot holds out, in (0, 1)."),
    mix: Optional[List[str]] = typer.Option(None, "--mix", help="Other shards every trainer stage mixes in, as SHARDS=WEIGHT (repeatable; e.g. sde import fsd output=0.3): drawn with probability WEIGHT, --shards with the rest."),
    preset: str = typer.Option("full", "--preset", help="full (the GPU recipe, defaults below) or tiny (the whole chain in one to two minutes on a CPU; for trying it out)."),
    reference: Optional[str] = typer.Option(None, "--reference", help="Config of the heavy reference trained first (default: heavy; tiny preset: tiny-heavy)."),
    backbone_weights: Optional[Path] = typer.Option(None, "--backbone-weights", help="Local timm weights of the reference's backbone (.safetensors or weights-only .pt/.pth)."),
    feature_teacher: Optional[str] = typer.Option(None, "--feature-teacher", help="Feature teacher of the distill stage: onnx:FILE (outputs features_4..features_32, e.g. FoundationStereo's), torch:CKPT or hf:DIR (see distill). Without one the reference is trained without feature distillation, and a warning says so."),
    distill_steps: Optional[int] = typer.Option(None, "--distill-steps", help="Steps of the reference's distillation (full: 100000)."),
    tune_steps: Optional[int] = typer.Option(None, "--tune-steps", help="Steps of end-to-end training of the searched student before pruning (full: 10000; 0 skips it; our choice, the paper is silent)."),
    finetune_steps: Optional[int] = typer.Option(None, "--finetune-steps", help="Steps of the pruning retrain (full: 20000)."),
    search_steps: Optional[int] = typer.Option(None, "--search-steps", help="Training steps per search candidate (full: 300)."),
    search_workers: int = typer.Option(1, "--search-workers", help="Search candidates trained in parallel (local processes)."),
    budget_fraction: Optional[float] = typer.Option(None, "--budget-fraction", help="Search budget: cut this fraction of the searched blocks' reference time, in (0, 1) (full: 0.4; tiny: 0.15)."),
    budget_ms: Optional[float] = typer.Option(None, "--budget-ms", help="Search budget in ms instead (e.g. -40, the paper's on an RTX 3090)."),
    prune_ratio: Optional[float] = typer.Option(None, "--prune-ratio", help="Fraction of the refiner's channels removed (full: 0.6, the method's)."),
    batch_size: Optional[int] = typer.Option(None, "--batch-size", "-b", help="Samples per step and GPU of the distill and fine-tune stages (full: 8)."),
    num_workers: Optional[int] = typer.Option(None, "--num-workers", "-j", help="DataLoader workers per GPU (full: 4)."),
    device: Optional[str] = typer.Option(None, "--device", help="auto, cpu, cuda or cuda:N (full: auto; tiny: cpu)."),
    seed: int = typer.Option(0, "--seed", help="Seed of every stage."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON on stdout."),
) -> None:
    """The whole student chain: distill the heavy reference -> blockwise search down to the
    time budget -> tune the searched student end to end -> prune the refiner -> retrain it
    (distill --init --train-only refiner) -> export to ONNX. Every stage's output is in OUT;
    a re-run resumes. Multi-GPU: torchrun --nproc-per-node N $(which sde) train recipe ..."""
    from train.recipe import RecipeConfig, run_recipe
    from train.search import InfeasibleBudget

    if preset not in ("full", "tiny"):
        fail(f"--preset must be full or tiny, got {preset!r}")
    given = {"reference": reference, "backbone_weights": str(backbone_weights) if backbone_weights else None,
             "feature_teacher": feature_teacher, "distill_steps": distill_steps,
             "tune_steps": tune_steps, "finetune_steps": finetune_steps, "search_steps": search_steps, "budget_fraction": budget_fraction,
             "budget_ms": budget_ms, "prune_ratio": prune_ratio, "batch_size": batch_size, "num_workers": num_workers,
             "device": device}
    kw = {k: v for k, v in given.items() if v is not None}
    if budget_ms is not None and budget_fraction is None:
        kw["budget_fraction"] = None
    kw.update(val_shards=val_shards, search_workers=search_workers, seed=seed, val_split=val_split,
              val_fraction=val_fraction)
    try:
        kw["mix"] = parse_mix(mix)
        cfg = (RecipeConfig.tiny(shards, str(out), **kw) if preset == "tiny"
               else RecipeConfig(shards=shards, out=str(out), **kw))
        summary = run_recipe(cfg, log=lambda m: console.print(
            m, highlight=False, markup=False, style="bold yellow" if m.startswith("warning:") else None))
    except (ValueError, FileNotFoundError, FileExistsError, ImportError, InfeasibleBudget) as exc:
        fail(str(exc))
    if as_json:
        sys.stdout.write(json.dumps(summary, indent=1) + "\n")
    else:
        epe = "  ".join(f"{k} {v:.3f}" for k, v in summary["held_out_epe_px"].items())
        console.print(f"held-out EPE (px): {epe}; ONNX → {summary['stages']['export']['onnx']}", highlight=False)


# Blockwise search and refiner pruning (Fast-FoundationStereo's 2nd and 3rd acceleration steps).
from cli.train_search_cmd import prune, search  # noqa: E402

train_app.command("search")(search)
train_app.command("prune")(prune)
