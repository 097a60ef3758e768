"""``sde train recipe``: the whole student chain, distill -> search -> tune -> prune -> fine-tune -> export, resumable stage by stage.

Stages and their outputs, all under ``RUN``::

    RUN/recipe.json              the RecipeConfig (a re-run must keep it, bookkeeping aside)
    RUN/distill/                 the heavy reference (``reference`` config, default ``heavy``:
                                 APC Kd=17, residual 3D, disparity transformer), distilled
                                 from the curated pseudo-labels (a distill run dir; student/)
    RUN/search/                  blockwise search of its cost filter down to the time budget
                                 (candidates.parquet, pareto.json, pareto.svg, searched/)
    RUN/tune/                    the searched student fine-tuned end to end (``distill --init
                                 searched``, every part; ours: the paper is silent; skipped
                                 with ``tune_steps`` 0) -- the candidates were trained alone
    RUN/prune/pruned/            the tuned student's refiner pruned (ratio 0.6 by default)
    RUN/finetune/                the pruning retrain through the real trainer: ``distill
                                 --init pruned --train-only refiner --hidden-teacher tuned
                                 --no-init-loss`` (a distill run dir; student/)
    RUN/export/student.onnx      the fine-tuned student, exported and parity-checked
    RUN/summary.json             held-out EPE of every stage's model, paths, seconds per stage

Paths inside RUN are stored as ``$RUN/<relative>`` in stage.json and summary.json
(:func:`to_portable`), and the trainer stages compare their model inputs by content
(:func:`train.distill.input_digests`), so a copied or moved RUN folder resumes.

Each stage writes ``RUN/<stage>/stage.json`` last: a re-run skips stages that have
it and resumes the first that does not (distill and fine-tune from their newest
checkpoint, search from its stored candidates and timings, prune and export from
scratch: they are short). Held-out data (``val_shards``; with ``val_split`` source
or shot, whole sources or shots of ``shards``, :mod:`train.holdout`; else the last
tenth of ``shards``) is never trained on; it gives the search its Δerror, every stage
its EPE and the trainer stages their validation at every checkpoint (``val_epe`` in
their ``metrics.jsonl``). ``mix`` adds other shard sets (``sde import`` outputs) to
every trainer stage by weight (the search's fixed batches and the pruning's
importance batches come from ``shards``).

Under torchrun every rank runs :func:`run_recipe`; :data:`STAGE_RANKS` says where each
stage runs (docs/training-recipe.md, "Under torchrun"). Rank 0 alone writes recipe.json,
every stage.json and summary.json; the other ranks get its records.
"""

from __future__ import annotations

import dataclasses
import json
import time
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch
import torch.distributed as dist

from stereo_data_engine.student.checkpoint import load_student

from .distill import DistillConfig, config_from_dict, train
from .distributed import Ranks, init_distributed
from .holdout import VAL_SPLITS, Holdout, plan_holdout
from .loader import AugmentConfig, CuratedShards, expand_shards, make_loader

STAGES = ("distill", "search", "tune", "prune", "finetune", "export")
# Under torchrun: "every" rank runs the stage (the trainers are data-parallel, the search
# splits its candidates' training itself), or rank 0 alone ("main") while the others wait.
STAGE_RANKS = {"distill": "every", "search": "every", "tune": "every", "prune": "main", "finetune": "every",
               "export": "main"}
STAGE_FILE = "stage.json"
# May change between a run and its resumption (they do not change what is computed).
BOOKKEEPING = frozenset({"out", "device", "num_workers", "search_workers", "log_every", "ckpt_every"})
# Options added after runs were made with the values here: a recipe.json without the key ran with it.
ADDED_OPTIONS = {"mix": [], "val_split": "shards", "val_fraction": 0.1, "tune_steps": 0}

Log = Callable[[str], None]


def _quiet(_: str) -> None:
    pass


@dataclass
class RecipeConfig:
    """Every knob of the chain; defaults are the full-size GPU recipe (README: training).

    Data: ``shards``, ``val_shards`` (held out; default the last tenth of ``shards``),
    or ``val_split`` ``source``/``shot`` with ``val_fraction`` (whole sources or shots
    of ``shards`` held out); ``mix`` (``(SHARDS, weight)`` pairs drawn by every trainer
    stage with that probability, e.g. ``sde import fsd`` output).
    Stage 1: ``reference`` (student config spec of the heavy reference),
    ``backbone_weights`` (local timm weights of its backbone), ``feature_teacher``
    (``onnx:FILE``, ``torch:CKPT`` or ``hf:DIR``, see :mod:`train.feature_teacher`;
    None: no feature distillation, with a warning), ``distill_steps``.
    Shared by the trainer stages: ``crop``, ``batch_size``, ``lr``, ``warmup_steps``.
    Search: ``search_steps`` per candidate, ``budget_fraction`` (Δτ = −fraction × the
    searched blocks' reference time) or ``budget_ms``, ``search_restriction`` (as a
    ``--candidates`` file), fixed batches ``search_train_batches``/``search_val_batches``
    of ``search_crop``, timing at ``time_size``.
    Tune: ``tune_steps`` of end-to-end training of the searched student (0: none).
    Prune: ``prune_ratio``, ``round_to``, ``importance_batches``.
    Fine-tune: ``finetune_steps``. Export: ``export_iters`` (None: the config's).
    """

    shards: str
    out: str
    val_shards: str | None = None
    val_split: str = "shards"
    val_fraction: float = 0.1
    mix: tuple[tuple[str, float], ...] = ()
    reference: str = "heavy"
    backbone_weights: str | None = None
    feature_teacher: str | None = None
    distill_steps: int = 100_000
    crop: tuple[int, int] = (320, 736)
    batch_size: int = 8
    lr: float = 1e-4
    warmup_steps: int = 500
    num_workers: int = 4
    search_steps: int = 300
    search_workers: int = 1
    search_lr: float = 1e-3
    budget_fraction: float | None = 0.4
    budget_ms: float | None = None
    search_restriction: dict | None = None
    search_train_batches: int = 32
    search_val_batches: int = 8
    search_batch_size: int = 4
    search_crop: tuple[int, int] = (256, 512)
    time_size: tuple[int, int] = (480, 640)
    time_warmup: int = 3
    time_repeats: int = 10
    tune_steps: int = 10_000
    prune_ratio: float = 0.6
    round_to: int = 8
    importance_batches: int = 16
    finetune_steps: int = 20_000
    export_iters: int | None = None
    log_every: int = 50
    ckpt_every: int = 5000
    device: str = "auto"
    seed: int = 0
    extra: dict = field(default_factory=dict)  # free-form notes kept in recipe.json

    def __post_init__(self) -> None:
        for name in ("crop", "search_crop", "time_size"):
            setattr(self, name, tuple(int(v) for v in getattr(self, name)))
        self.mix = tuple((str(urls), float(weight)) for urls, weight in self.mix)
        problems = []
        if self.val_split not in VAL_SPLITS:
            problems.append(f"val_split must be one of {VAL_SPLITS}, got {self.val_split!r}")
        if self.val_split != "shards" and self.val_shards is not None:
            problems.append("give val_shards or val_split source/shot, not both")
        if not 0 < self.val_fraction < 1:
            problems.append(f"val_fraction must be in (0, 1), got {self.val_fraction}")
        if any(not 0 < w < 1 for _, w in self.mix) or sum(w for _, w in self.mix) >= 1:
            problems.append("mix weights must be in (0, 1) and sum to < 1 (the curated shards take the rest)")
        if self.tune_steps < 0:
            problems.append("tune_steps must be >= 0")
        for name in ("distill_steps", "batch_size", "search_steps", "search_workers", "search_train_batches",
                     "search_val_batches", "search_batch_size", "time_repeats", "round_to", "importance_batches",
                     "finetune_steps", "log_every", "ckpt_every"):
            if getattr(self, name) < 1:
                problems.append(f"{name} must be >= 1")
        if self.budget_ms is None and self.budget_fraction is None:
            problems.append("give budget_fraction or budget_ms")
        if self.budget_fraction is not None and not 0 < self.budget_fraction < 1:
            problems.append(f"budget_fraction must be in (0, 1), got {self.budget_fraction}")
        if not 0 <= self.prune_ratio < 1:
            problems.append(f"prune_ratio must be in [0, 1), got {self.prune_ratio}")
        if self.export_iters is not None and self.export_iters < 0:
            problems.append("export_iters must be >= 0")
        if problems:
            raise ValueError("invalid RecipeConfig: " + "; ".join(problems))

    @staticmethod
    def tiny(shards: str, out: str, **kw) -> "RecipeConfig":
        """The whole chain in one to two minutes on a CPU: the tiny heavy reference, a few
        steps per stage, one candidate in seven of the nine blocks, small timing inputs."""
        base = dict(
            shards=shards, out=out, reference="tiny-heavy", distill_steps=30, crop=(48, 64), batch_size=2, lr=2e-3,
            warmup_steps=0, num_workers=0, search_steps=10, search_train_batches=2, search_val_batches=1,
            search_batch_size=2, search_crop=(48, 64), time_size=(64, 96), time_warmup=1, time_repeats=3,
            search_restriction={"blocks": {"0": ["apc-d3"], "1": ["apc-d3-m12"], "2": ["excite"], "3": [],
                                           "4": ["dt-l1-h2-f2"], "5": [], "6": ["excite"], "7": ["apc-d3-m8"],
                                           "8": ["excite"]}},
            budget_fraction=0.15, round_to=4, importance_batches=2, tune_steps=6, finetune_steps=6, log_every=5,
            ckpt_every=10,
            device="cpu",
        )
        base.update(kw)
        return RecipeConfig(**base)

    def to_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @staticmethod
    def from_dict(data: typing.Mapping) -> "RecipeConfig":
        return config_from_dict(RecipeConfig, data)


def split_shards(shards: str, val_shards: str | None) -> tuple[list[str], list[str]]:
    """Training and held-out shard lists: ``val_shards`` (must not overlap), or the
    last tenth (at least one) of ``shards`` (held-out data is never trained on).
    Messages name the options (``--shards``, ``--val-shards``) of every command using it."""
    train_urls = expand_shards(shards)
    if val_shards is not None:
        val = expand_shards(val_shards)
        overlap = sorted(set(train_urls) & set(val))
        if overlap:
            raise ValueError(f"--val-shards overlaps --shards ({overlap[:3]}...): held-out data must be unseen")
        return train_urls, val
    if len(train_urls) < 2:
        raise ValueError("one shard only: give --val-shards, or curate at least two shards so one can be held out")
    n_val = max(1, len(train_urls) // 10)
    return train_urls[:-n_val], train_urls[-n_val:]


def fixed_batches(urls: list[str], count: int, batch_size: int, crop: tuple[int, int], seed: int, *,
                  holdout: Holdout | None = None, held_out: bool = False) -> list[dict]:
    """``count`` batches of seeded crops without augmentation (the same on every run);
    with ``holdout``, of its held-out side (``held_out``) or of the rest."""
    from .search import take_batches

    stream = CuratedShards(urls, augment=AugmentConfig.off(crop=crop), shuffle_buffer=0, seed=seed, holdout=holdout,
                           held_out=held_out)
    return take_batches(make_loader(stream, batch_size), count)


@dataclass(frozen=True)
class DataSplit:
    """The recipe's training and held-out data: two shard lists, or one list split by
    source or shot (``holdout``, :mod:`train.holdout`)."""

    train_urls: list[str]
    val_urls: list[str]
    holdout: Holdout | None = None

    def batches(self, held_out: bool, count: int, batch_size: int, crop: tuple[int, int], seed: int) -> list[dict]:
        urls = self.val_urls if held_out else self.train_urls
        return fixed_batches(urls, count, batch_size, crop, seed, holdout=self.holdout, held_out=held_out)

    def trainer_options(self, cfg: "RecipeConfig") -> dict:
        """The :class:`DistillConfig` data fields of a trainer stage."""
        data = {"shards": "::".join(self.train_urls), "mix": cfg.mix}
        if self.holdout is None:
            return {**data, "val_shards": "::".join(self.val_urls)}
        return {**data, "val_split": self.holdout.by, "val_fraction": cfg.val_fraction}


def split_data(cfg: "RecipeConfig") -> DataSplit:
    """:func:`split_shards`, or with ``val_split`` source/shot a :func:`train.holdout.plan_holdout`
    of ``shards`` (refused, naming the options, when there is one source only)."""
    if cfg.val_split == "shards":
        return DataSplit(*split_shards(cfg.shards, cfg.val_shards))
    urls = expand_shards(cfg.shards)
    return DataSplit(urls, urls, plan_holdout(urls, cfg.val_split, cfg.val_fraction, cfg.seed))


RUN_PREFIX = "$RUN/"  # how a path inside RUN is stored in stage.json and summary.json


def to_portable(value, run: Path):
    """``value`` (a JSON-ready record) with every absolute path string inside ``run``
    rewritten as ``$RUN/relative``: a copied or moved RUN folder still resumes."""
    if isinstance(value, dict):
        return {k: to_portable(v, run) for k, v in value.items()}
    if isinstance(value, list):
        return [to_portable(v, run) for v in value]
    if isinstance(value, str) and value.startswith("/"):
        try:
            return RUN_PREFIX + Path(value).resolve().relative_to(run.resolve()).as_posix()
        except ValueError:  # outside RUN: kept as given
            return value
    return value


def from_portable(value, run: Path):
    """The inverse of :func:`to_portable` for the RUN folder where the record is read."""
    if isinstance(value, dict):
        return {k: from_portable(v, run) for k, v in value.items()}
    if isinstance(value, list):
        return [from_portable(v, run) for v in value]
    if isinstance(value, str) and value.startswith(RUN_PREFIX):
        return str(run / value[len(RUN_PREFIX):])
    return value


def _done(run: Path, stage: str) -> dict | None:
    marker = run / stage / STAGE_FILE
    return from_portable(json.loads(marker.read_text()), run) if marker.is_file() else None


def _mark(run: Path, stage: str, record: dict) -> dict:
    marker = run / stage / STAGE_FILE
    tmp = marker.with_name(STAGE_FILE + ".tmp")
    tmp.write_text(json.dumps(to_portable(record, run), indent=1) + "\n")
    tmp.replace(marker)  # written last: a stage with stage.json is complete
    return record


def _check_config(run: Path, cfg: RecipeConfig) -> None:
    path = run / "recipe.json"
    if path.is_file():
        saved = json.loads(path.read_text())
        current = cfg.to_dict()
        changed = sorted(k for k in set(saved) | set(current)
                         if k not in BOOKKEEPING and saved.get(k, ADDED_OPTIONS.get(k)) != current.get(k))
        if changed:
            raise ValueError(f"{run} was started with different {changed}; use the same options or a new --out")
    run.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(cfg.to_dict(), indent=1) + "\n")


def feature_teacher_warning(cfg: RecipeConfig) -> str | None:
    """The warning line :func:`run_recipe` logs (and keeps in the summary) when the
    distill stage has no feature teacher; None when it has one."""
    if cfg.feature_teacher:
        return None
    return ("warning: no --feature-teacher: the reference is trained on the pseudo-labels alone, WITHOUT feature "
            "distillation (the paper's ablation: Middlebury-H BP-2 2.87 without, 2.20 with MSE distillation); "
            "give --feature-teacher onnx:FILE (e.g. FoundationStereo's features_4..features_32) or torch:CKPT")


def _require_shared(run: Path) -> None:
    if not (run / "recipe.json").is_file():
        raise FileNotFoundError(f"{run / 'recipe.json'}, written by rank 0, is not visible on this rank: under "
                                "torchrun --out must be on storage every rank sees")


def run_recipe(cfg: RecipeConfig, log: Log = _quiet) -> dict:
    """Run (or resume) the chain; returns the summary also written to ``RUN/summary.json``.

    Without ``feature_teacher`` the chain still runs, but says so first
    (:func:`feature_teacher_warning`) and records it in ``summary["warnings"]``.
    Under torchrun every rank calls it and gets the same summary; rank 0 alone logs,
    but for the other ranks' own search training lines."""
    data = split_data(cfg)  # bad inputs fail before anything is written
    owns_group = not dist.is_initialized()
    env, device = init_distributed(cfg.device)  # once, for every stage (train() keeps a group it did not make)
    try:
        ranks = Ranks(env)
        summary = _run_stages(cfg, data, str(device), ranks, log)
        ranks.close()
        return summary
    finally:
        if owns_group and env.distributed and dist.is_initialized():
            dist.destroy_process_group()


def _run_stages(cfg: RecipeConfig, data: DataSplit, device: str, ranks: Ranks, log: Log) -> dict:
    from .search import SearchSettings, evaluate_epe, run_search

    run = Path(cfg.out)
    say = log if ranks.is_main else _quiet  # one copy of every line
    ranks.on_main(lambda: _check_config(run, cfg), "the recipe.json check")
    ranks.on_every(lambda: _require_shared(run), "the shared-storage check")
    warnings = [w for w in (feature_teacher_warning(cfg),) if w]
    for warning in warnings:
        say(warning)
    records: dict[str, dict] = {}

    def trainer(stage: str, **kw) -> dict:
        dcfg = DistillConfig(out=str(run / stage), crop=cfg.crop, batch_size=cfg.batch_size,
                             lr=cfg.lr, warmup_steps=cfg.warmup_steps, num_workers=cfg.num_workers,
                             log_every=cfg.log_every, ckpt_every=cfg.ckpt_every, device=device, seed=cfg.seed,
                             val_every=cfg.ckpt_every, val_samples=16, **data.trainer_options(cfg), **kw)
        summary = train(dcfg, log=say)  # the data's warnings (benchmark pairs, shared sources), said once
        return {"student": summary["student"], "steps": summary["step"], "metrics": summary["metrics"],
                "warnings": summary.get("warnings", [])}

    def stage_distill() -> dict:
        return trainer("distill", student=cfg.reference, backbone_weights=cfg.backbone_weights,
                       feature_teacher=cfg.feature_teacher, steps=cfg.distill_steps)

    def stage_search() -> dict:
        settings = SearchSettings(
            steps=cfg.search_steps, lr=cfg.search_lr, workers=cfg.search_workers, device=device,
            budget_ms=cfg.budget_ms, budget_fraction=cfg.budget_fraction if cfg.budget_ms is None else None,
            time_size=cfg.time_size, warmup=cfg.time_warmup, repeats=cfg.time_repeats, seed=cfg.seed,
        )
        train_b = val_b = None  # rank 0 alone stores them; the other ranks read the stored file
        if ranks.is_main:
            train_b = data.batches(False, cfg.search_train_batches, cfg.search_batch_size, cfg.search_crop, cfg.seed)
            val_b = data.batches(True, cfg.search_val_batches, cfg.search_batch_size, cfg.search_crop, cfg.seed)
        restriction = None
        if cfg.search_restriction is not None:  # the --candidates file format, block keys as strings
            restriction = {**cfg.search_restriction}
            if "blocks" in restriction:
                restriction["blocks"] = {int(k): v for k, v in restriction["blocks"].items()}
        summary = run_search(records["distill"]["student"], run / "search", train_b, val_b, settings, restriction, log,
                             ranks)
        summary.pop("rows")
        return {"student": summary["checkpoint"], "chosen": summary["chosen"], "plot": summary.get("plot"),
                "table": summary["table"], "timing_device": summary["timing_device"]}

    def stage_tune() -> dict:
        # Ours (the paper is silent): the search trained each candidate alone against the
        # frozen reference; the assembled student is trained end to end before pruning.
        if cfg.tune_steps == 0:
            return {"student": records["search"]["student"], "steps": 0, "skipped": True}
        return trainer("tune", init=records["search"]["student"], feature_teacher=cfg.feature_teacher,
                       steps=cfg.tune_steps)

    def stage_prune() -> dict:
        from .prune import prune_refiner, save_pruned

        model = load_student(records["tune"]["student"], map_location=device).eval()
        batches = data.batches(False, cfg.importance_batches, cfg.search_batch_size, cfg.search_crop, cfg.seed + 1)
        result = prune_refiner(model, batches, ratio=cfg.prune_ratio, round_to=cfg.round_to)
        path = save_pruned(result, run / "prune" / "pruned")
        return {"student": str(path), "widths_before": result.widths_before, "widths_after": result.widths_after,
                "refiner_params_before": result.params_before, "refiner_params_after": result.params_after}

    def stage_finetune() -> dict:
        return trainer("finetune", init=records["prune"]["student"], train_only=("refiner",),
                       hidden_teacher=records["tune"]["student"], init_loss=False, steps=cfg.finetune_steps)

    def stage_export() -> dict:
        from .export import DEFAULT_ITERS, export_onnx

        path = run / "export" / "student.onnx"
        iters = cfg.export_iters if cfg.export_iters is not None else load_student(
            records["finetune"]["student"]).config.refiner.iterations
        report = export_onnx(records["finetune"]["student"], path, iters=iters if iters is not None else DEFAULT_ITERS)
        return {"onnx": str(path), "parity_max_abs_diff_px": report.max_abs_diff_px, "iters": iters}

    def run_stage(stage: str, work: Callable[[], dict]) -> dict:
        """``work`` timed, on the ranks :data:`STAGE_RANKS` names; rank 0 writes its
        stage.json (:func:`_mark`); every rank returns rank 0's record."""
        def timed() -> dict:
            if ranks.is_main:
                (run / stage).mkdir(parents=True, exist_ok=True)
            start = time.perf_counter()
            record = work()
            record["seconds"] = round(time.perf_counter() - start, 2)
            return record

        if STAGE_RANKS[stage] == "main":
            return ranks.on_main(lambda: _mark(run, stage, timed()), f"the {stage} stage")
        record = timed()
        return ranks.on_main(lambda: _mark(run, stage, record), f"the {stage} stage")

    steps = {"distill": stage_distill, "search": stage_search, "tune": stage_tune, "prune": stage_prune,
             "finetune": stage_finetune, "export": stage_export}
    for stage in STAGES:
        done = ranks.on_main(lambda: _done(run, stage), f"reading {stage}/{STAGE_FILE}")  # one decision for all
        if done is not None:
            say(f"{stage}: done ({run / stage / STAGE_FILE})")
            records[stage] = done
            continue
        say(f"{stage}: running")
        records[stage] = run_stage(stage, steps[stage])
        say(f"{stage}: finished in {records[stage]['seconds']:.1f} s")

    def evaluate_held_out() -> dict:
        held_out = data.batches(True, cfg.search_val_batches, cfg.search_batch_size, cfg.search_crop, cfg.seed)
        models = {stage: records[stage]["student"] for stage in ("distill", "search", "tune", "prune", "finetune")}
        for record in records.values():  # the trainers' data warnings, once each
            warnings.extend(w for w in record.get("warnings", []) if w not in warnings)
        epe = {}
        for stage, path in models.items():
            model = load_student(path, map_location=device)
            epe[stage] = evaluate_epe(model, held_out)
            del model
        summary = {"run": str(run), "stages": records, "held_out_epe_px": epe, "warnings": warnings,
                   "feature_teacher": cfg.feature_teacher,
                   "held_out": data.holdout.describe() if data.holdout is not None else
                   {"by": "shards", "shards": len(data.val_urls)},
                   "parameters": {s: sum(p.numel() for p in load_student(p).parameters()) for s, p in models.items()}}
        (run / "summary.json").write_text(json.dumps(to_portable(summary, run), indent=1) + "\n")
        return summary

    summary = ranks.on_main(evaluate_held_out, "the held-out evaluation")
    if torch.cuda.is_available():
        torch.cuda.empty_cache()
    return summary


__all__ = ["ADDED_OPTIONS", "BOOKKEEPING", "DataSplit", "STAGES", "STAGE_FILE", "STAGE_RANKS", "RecipeConfig", "feature_teacher_warning",
           "fixed_batches", "from_portable", "run_recipe", "split_data", "split_shards", "to_portable"]
