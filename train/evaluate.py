"""Zero-shot evaluation of stereo models on the standard benchmarks (``sde eval``).

``evaluate(models, dataset)`` runs every model on every pair of one benchmark
(:mod:`train.datasets`) and scores it with :mod:`train.metrics` on the
non-occluded and on all pixels with ground truth, so a student, its teacher
and the classical baseline land side by side in one table.

A MODEL is any of (:func:`load_model`):

- a student checkpoint folder (``config.json`` + ``model.safetensors``) or
  ``torch:CKPT`` -- run with :class:`~stereo_data_engine.label.backends.torch_teacher.TorchTeacher`,
  honouring ``iters`` and ``amp``;
- an ``.onnx`` file (e.g. from ``sde export``) -- onnxruntime, the
  ``onnx:`` teacher's conventions;
- any other curation teacher SPEC (``sgbm``, ``onnx:FILE``, ``files:DIR``),
  built by :func:`stereo_data_engine.label.backends.build_teacher`. SGBM searches
  ``[0, max_disparity)`` px, the sample's hint (Middlebury ``ndisp``) when
  there is one. A ``files:DIR`` teacher finds each pair's map by its name.

Outputs: :class:`EvalResult` with one row per image per model
(:meth:`EvalResult.write_parquet`), set aggregates per model and region
(:meth:`EvalResult.to_json`), a rich table (:func:`summary_table`) and
optional panels of the worst images (left | ground truth | prediction | error).

A backend failure on one pair (:class:`~stereo_data_engine.label.backends.BackendError`,
e.g. a missing ``files:`` map) is a row with its ``error`` and no metrics,
counted as ``n_failed`` -- never silently dropped. Anything else is a bug or a
broken benchmark file and stops the run.
"""

from __future__ import annotations

import heapq
import json
import math
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np

from stereo_data_engine.label.backends import BackendError, FrameRef, build_teacher
from stereo_data_engine.label.backends.base import Teacher
from stereo_data_engine.conventions import sanitize_name
from stereo_data_engine.inspect.panel import colorize_disparity

from .datasets import BenchmarkDataset, BenchmarkSample, open_dataset
from .leakage import RECORD_FILE, read_record, seen_pairs
from .metrics import (
    BAD_PIXEL_THRESHOLDS_PX,
    METRIC_DEFINITIONS,
    REGIONS,
    ErrorCounts,
    aggregate,
    bp_name,
    error_counts,
    metric_names,
)

DEFAULT_MAX_DISPARITY = 256  # px; SGBM's search range when a sample has no hint
TEACHER_SPEC_KINDS = ("sgbm", "files", "onnx", "torch")
SGBM_STEP = 16  # OpenCV's num_disparities granularity


class SeenPairsError(ValueError):
    """A model asked to be scored zero-shot on benchmark pairs it was trained on."""


class ModelSpecError(ValueError):
    """A MODEL argument that is neither a checkpoint, an ONNX file nor a teacher SPEC."""


# ---------------------------------------------------------------------------
# Models


@dataclass
class EvalModel:
    """A model under evaluation: a curation :class:`Teacher` plus its label.

    label: the MODEL argument as given (unique within a run).
    kind: ``student`` (checkpoint), ``onnx`` (ONNX file) or the teacher kind (``sgbm``, ``files``, ...).
    """

    label: str
    kind: str
    backend: Teacher
    params: dict = field(default_factory=dict)
    training_record: dict | None = None  # a student checkpoint's training_data.json (train.leakage)

    @property
    def identity(self) -> dict:
        backend = self.backend.identity.to_json()
        return {"label": self.label, "kind": self.kind, "backend": backend, "eval_params": self.params}

    def predict(
        self, left: np.ndarray, right: np.ndarray, *, name: str, max_disparity: float | None = None
    ) -> np.ndarray:
        """uint8 ``(H, W, 3)`` RGB pair → float32 ``(H, W)`` left disparity (px, NaN = no answer).

        ``max_disparity`` (px) sets SGBM's search range (rounded up to 16, at most
        what the width allows); learned models ignore it. ``name`` is how a
        ``files:`` teacher finds its map.
        """
        lo, num = search_range(left.shape[1], max_disparity)
        out = self.backend(left, right, min_disparity=lo, num_disparities=num, ref=FrameRef(key=name, stem=name))
        disp = np.asarray(out.disparity, dtype=np.float32)
        if disp.shape != left.shape[:2]:
            raise BackendError(f"{self.label}: returned a {disp.shape} map for a {left.shape[:2]} pair")
        return disp

    def predict_batch(
        self, lefts: Sequence[np.ndarray], rights: Sequence[np.ndarray], *, names: Sequence[str],
        max_disparity: float | None = None,
    ) -> list[np.ndarray]:
        """Several pairs: one batched call for backends with ``predict_batch``
        (torch, onnx), else one :meth:`predict` per pair."""
        batched = getattr(self.backend, "predict_batch", None)
        if batched is None:
            return [self.predict(l, r, name=n, max_disparity=max_disparity) for l, r, n in zip(lefts, rights, names)]
        return [np.asarray(o.disparity, dtype=np.float32) for o in batched(list(lefts), list(rights))]


def search_range(width: int, max_disparity: float | None) -> tuple[int, int]:
    """``(min_disparity, num_disparities)`` for a teacher: ``[0, ceil16(max_disparity))``
    px, shrunk to the largest multiple of 16 that fits in ``width``."""
    max_d = DEFAULT_MAX_DISPARITY if max_disparity is None else float(max_disparity)
    if not (max_d > 0 and math.isfinite(max_d)):
        raise ValueError(f"max_disparity must be a positive number of px, got {max_disparity!r}")
    num = int(math.ceil(max_d / SGBM_STEP)) * SGBM_STEP
    fits = (width - 1) // SGBM_STEP * SGBM_STEP
    if fits < SGBM_STEP:
        raise ValueError(f"a {width} px wide image is too narrow for a disparity search (needs > {SGBM_STEP} px)")
    return 0, min(num, fits)


def load_model(
    spec: str, *, device: str = "auto", iters: int | None = None, amp: bool = False, batch_size: int = 1,
    label: str | None = None,
) -> EvalModel:
    """MODEL argument → :class:`EvalModel` (see the module docstring).

    device: ``auto`` | ``cpu`` | ``cuda`` | ``cuda:N`` for the model kinds.
    iters: refinement iterations of student checkpoints (None: the config's);
        an ONNX export has its iteration count baked in.
    amp: autocast (bf16/fp16) for student checkpoints on CUDA; off by default so
        that numbers are float32.
    batch_size: pairs per forward pass for batched calls (torch, onnx).

    Raises :class:`ModelSpecError` for an unrecognisable MODEL and
    :class:`~stereo_data_engine.label.backends.BackendConfigError` for an unusable one.
    """
    spec = str(spec).strip()
    if not spec:
        raise ModelSpecError("MODEL is empty")
    label = label or spec
    if iters is not None and (isinstance(iters, bool) or not isinstance(iters, int) or iters < 0):
        raise ValueError(f"iters must be an int >= 0 or None, got {iters!r}")
    path = Path(spec)
    kind, sep, arg = spec.partition(":")
    kind = kind.strip().lower()
    is_spec = bool(sep and kind in TEACHER_SPEC_KINDS) or spec.lower() == "sgbm"
    if (sep and kind == "torch") or (not is_spec and path.is_dir()):
        ckpt = Path(arg) if sep else path
        if not ckpt.is_dir() or not (ckpt / "config.json").is_file():
            raise ModelSpecError(f"MODEL {spec!r}: {ckpt} is not a student checkpoint folder (no config.json)")
        from stereo_data_engine.label.backends.torch_teacher import TorchTeacher

        backend = TorchTeacher(ckpt, device=device, iters=iters, amp=amp, batch_size=batch_size, spec=spec)
        return EvalModel(label, "student", backend, {"iters": backend.iters, "amp": amp, "device": device},
                         read_record(ckpt))
    if is_spec:
        backend = build_teacher(spec, device=device, batch_size=batch_size)
        return EvalModel(label, backend.identity.kind, backend, {"device": device})
    if path.suffix.lower() == ".onnx":
        if not path.is_file():
            raise ModelSpecError(f"MODEL {spec!r}: no such ONNX file")
        from stereo_data_engine.label.backends.onnx_teacher import OnnxTeacher

        backend = OnnxTeacher(path, device=device, batch_size=batch_size, spec=spec)
        return EvalModel(label, "onnx", backend, {"device": device}, read_record(path))
    raise ModelSpecError(
        f"MODEL {spec!r}: not a student checkpoint folder (config.json + model.safetensors), an .onnx file, "
        f"or a teacher SPEC ({', '.join(k if k == 'sgbm' else k + ':PATH' for k in TEACHER_SPEC_KINDS)})"
    )


def unique_labels(specs: Sequence[str]) -> list[str]:
    """The specs as labels, ``#2``, ``#3``... appended to repeats."""
    seen: dict[str, int] = {}
    out = []
    for s in specs:
        seen[s] = seen.get(s, 0) + 1
        out.append(s if seen[s] == 1 else f"{s}#{seen[s]}")
    return out


# ---------------------------------------------------------------------------
# Evaluation


@dataclass(frozen=True)
class Protocol:
    """How a benchmark's published table is computed: region, averaging over images,
    headline metric (a key of :func:`train.metrics.metric_names`)."""

    name: str
    region: str
    average: str
    metric: str
    label: str

    def describe(self) -> str:
        where = {"nonocc": "non-occluded pixels", "all": "all labelled pixels"}[self.region]
        how = {"pixel": "pixel-weighted over images", "image": "averaged per image"}[self.average]
        return f"{self.name} protocol: {self.label} on {where}, {how}"


# The protocols of the method's tables (Fast-FoundationStereo, FoundationStereo: zero-shot
# on non-occluded pixels): Middlebury H/Q BP-2 (mask0nocc = 255) and ETH3D BP-1, each
# image's rate averaged over the images; KITTI 2012/2015 D1 (error > 3 px and > 5 %) on
# the non-occluded (disp_noc) pixels, pooled over every pixel of the set as KITTI's
# devkit accumulates it. A set without non-occluded masks falls back to all labelled
# pixels, and the table then says it departs from the protocol.
PROTOCOLS = {
    "middlebury": Protocol("Middlebury", "nonocc", "image", bp_name(2), "BP-2"),
    "eth3d": Protocol("ETH3D", "nonocc", "image", bp_name(1), "BP-1"),
    "kitti": Protocol("KITTI", "nonocc", "pixel", "d1_pct", "D1"),
}


def protocol_for(kind: str, has_nonocc: bool = True) -> Protocol:
    """The protocol of a dataset kind (``middlebury-H``, ``eth3d``, ``kitti2015``, ...);
    a ``folder`` set: EPE, pixel-weighted, non-occluded pixels when it has masks."""
    for prefix, protocol in PROTOCOLS.items():
        if kind.lower().startswith(prefix):
            return protocol
    return Protocol("folder", "nonocc" if has_nonocc else "all", "pixel", "epe_px", "EPE")


@dataclass
class EvalResult:
    """rows: one dict per image per model (see :func:`row_columns`).
    summary: label → ``{"nonocc": aggregate, "all": aggregate, "n_failed", "time_ms_median"}``
    (aggregates as :func:`train.metrics.aggregate`)."""

    dataset: dict
    models: list[dict]
    rows: list[dict]
    summary: dict[str, dict]
    thresholds_px: tuple[float, ...] = BAD_PIXEL_THRESHOLDS_PX
    panels: dict[str, list[str]] = field(default_factory=dict)

    @property
    def protocol(self) -> Protocol:
        return protocol_for(self.dataset["kind"], bool(self.dataset.get("nonocc_masks", True)))

    def to_json(self) -> dict:
        p = self.protocol
        return {
            "dataset": self.dataset,
            "protocol": {"name": p.name, "region": p.region, "average": p.average, "metric": p.metric,
                         "label": p.label, "description": p.describe()},
            "thresholds_px": list(self.thresholds_px),
            "definitions": METRIC_DEFINITIONS,
            "models": [{**m, "summary": self.summary[m["label"]]} for m in self.models],
            "panels": self.panels,
        }

    def write_parquet(self, path: str | Path) -> Path:
        """One row per image per model; metric columns ``<region>_<metric>`` (null when undefined)."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        types = {"string": pa.string(), "int64": pa.int64(), "float64": pa.float64()}
        schema = pa.schema([(name, types[t]) for name, t in row_columns(self.thresholds_px)])
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        pq.write_table(pa.Table.from_pylist(self.rows, schema=schema), tmp)
        tmp.replace(path)
        return path


def row_columns(thresholds_px: Sequence[float] = BAD_PIXEL_THRESHOLDS_PX) -> list[tuple[str, str]]:
    """(name, type) of the per-image rows: ``model, model_kind, dataset, image,
    height, width, time_ms, error``, then per region ``<region>_n_px`` and
    ``<region>_<metric>`` for every metric of :func:`train.metrics.metric_names`."""
    cols = [
        ("model", "string"), ("model_kind", "string"), ("dataset", "string"), ("image", "string"),
        ("height", "int64"), ("width", "int64"), ("time_ms", "float64"), ("error", "string"),
    ]
    for region in REGIONS:
        cols.append((f"{region}_n_px", "int64"))
        cols.extend((f"{region}_{m}", "float64") for m in metric_names(thresholds_px))
    return cols


def evaluate(
    models: str | Sequence[str] | Sequence[EvalModel],
    dataset: str | BenchmarkDataset,
    *,
    resolution: str | None = None,
    device: str = "auto",
    iters: int | None = None,
    amp: bool = False,
    max_disparity: float | None = None,
    limit: int | None = None,
    thresholds_px: Sequence[float] = BAD_PIXEL_THRESHOLDS_PX,
    out_dir: str | Path | None = None,
    worst: int = 0,
    rank_by: str = "epe_px",
    region: str | None = None,
    progress: Callable[[int, int, str], None] | None = None,
    allow_seen: bool = False,
) -> EvalResult:
    """Evaluate one or several models on one benchmark.

    Args:
        models: MODEL argument(s) (see :func:`load_model`) or built :class:`EvalModel`.
        dataset: a dataset SPEC ``KIND:DIR`` (:func:`train.datasets.open_dataset`) or a dataset.
        resolution: Middlebury F/H/Q for a ``middlebury:DIR`` SPEC.
        device, iters, amp: as :func:`load_model`.
        max_disparity: SGBM's search range (px) where a sample has no hint
            (default :data:`DEFAULT_MAX_DISPARITY`).
        limit: evaluate the first ``limit`` pairs only.
        thresholds_px: BP-X thresholds.
        out_dir: if given, writes ``per_image.parquet``, ``summary.json`` and
            (with ``worst``) ``panels/<model>/<rank>_<image>.png`` there (``<model>``:
            the label reduced to ``[A-Za-z0-9-]``, ``-2``... on a clash; ties in
            ``rank_by`` keep dataset order).
        worst: panels of this many worst images per model (needs ``out_dir``).
        rank_by: per-image metric that orders "worst" (``epe_px``, ``bp2_pct``, ``d1_pct``...).
        region: region of ``rank_by`` (default: ``nonocc`` if the dataset has
            non-occluded masks, else ``all``).
        progress: called as ``progress(done, total, image_name)`` after each pair.
        allow_seen: score a student checkpoint (or its ONNX export) on pairs its
            ``training_data.json`` says it was trained on (imported into its training
            shards); without it that is refused (:class:`SeenPairsError`). The summary's ``seen_in_training`` counts them
            (None: the checkpoint keeps no record, so leakage could not be checked).
    """
    if worst < 0:
        raise ValueError(f"worst must be >= 0, got {worst}")
    if worst and out_dir is None:
        raise ValueError("panels of the worst images need an output folder (out_dir)")
    names_ok = [m for m in metric_names(thresholds_px) if m != "density_pct"]  # higher = worse for these
    if rank_by not in names_ok:
        raise ValueError(f"rank_by {rank_by!r}: choose one of {', '.join(names_ok)}")
    if region is not None and region not in REGIONS:
        raise ValueError(f"region {region!r}: choose one of {', '.join(REGIONS)}")
    ds = open_dataset(dataset, resolution=resolution) if isinstance(dataset, str) else dataset
    ds = ds.limit(limit)
    if isinstance(models, (str, EvalModel)):
        models = [models]
    if not models:
        raise ValueError("no MODEL to evaluate")
    if all(isinstance(m, str) for m in models):
        labels = unique_labels(list(models))  # type: ignore[arg-type]
        built = [load_model(m, device=device, iters=iters, amp=amp, label=lab) for m, lab in zip(models, labels)]
    elif all(isinstance(m, EvalModel) for m in models):
        built = list(models)  # type: ignore[arg-type]
        if len({m.label for m in built}) != len(built):
            raise ValueError("models need distinct labels")
    else:
        raise TypeError("models must all be MODEL strings or all EvalModel objects")
    thresholds = tuple(float(t) for t in thresholds_px)
    seen = {m.label: seen_pairs(m.training_record, ds.kind, ds.names) for m in built}
    for model in built:
        if seen[model.label] and not allow_seen:
            names = seen[model.label]
            raise SeenPairsError(
                f"{model.label} was trained on {len(names)} of the {len(ds)} {ds.kind} pairs evaluated "
                f"({', '.join(names[:4])}{', ...' if len(names) > 4 else ''}; its {RECORD_FILE}): the numbers would "
                "not be zero-shot. Evaluate on other pairs, or pass --allow-seen to score it anyway (the summary "
                "then counts the seen pairs)")

    rows: list[dict] = []
    counts: dict[str, list[dict[str, ErrorCounts | None]]] = {m.label: [] for m in built}
    failed: dict[str, int] = {m.label: 0 for m in built}
    times: dict[str, list[float]] = {m.label: [] for m in built}
    heaps: dict[str, list] = {m.label: [] for m in built}
    any_mask = False
    for i, name in enumerate(ds.names):
        sample = ds.load(name)
        any_mask |= sample.nonocc is not None
        for model in built:
            row = {
                "model": model.label, "model_kind": model.kind, "dataset": ds.kind, "image": name,
                "height": int(sample.gt.shape[0]), "width": int(sample.gt.shape[1]), "time_ms": None, "error": None,
            }
            start = time.perf_counter()
            try:
                pred = model.predict(sample.left, sample.right, name=name, max_disparity=sample.max_disparity or max_disparity)
            except BackendError as exc:
                row["error"] = str(exc)
                failed[model.label] += 1
                rows.append(_fill_row(row, None, thresholds))
                counts[model.label].append({r: None for r in REGIONS})
                continue
            row["time_ms"] = 1000.0 * (time.perf_counter() - start)
            times[model.label].append(row["time_ms"])
            per_region = {
                "nonocc": None if sample.nonocc is None else error_counts(pred, sample.gt, sample.nonocc, thresholds),
                "all": error_counts(pred, sample.gt, None, thresholds),
            }
            counts[model.label].append(per_region)
            rows.append(_fill_row(row, per_region, thresholds))
            if worst:
                reg = region or ("nonocc" if sample.nonocc is not None else "all")
                c = per_region[reg]
                score = None if c is None else c.metrics()[rank_by]
                if score is not None:
                    entry = (score, -i, name, reg, pred)  # (score, -i) is unique: arrays are never compared
                    if len(heaps[model.label]) < worst:
                        heapq.heappush(heaps[model.label], entry)
                    else:
                        heapq.heappushpop(heaps[model.label], entry)
        if progress is not None:
            progress(i + 1, len(ds), name)

    summary = {}
    for model in built:
        summary[model.label] = {
            **{r: aggregate(c.get(r) for c in counts[model.label]) for r in REGIONS},
            "n_failed": failed[model.label],
            "time_ms_median": statistics.median(times[model.label]) if times[model.label] else None,
            # None: a trained model that keeps no record (an ONNX file, an older checkpoint): unchecked.
            "seen_in_training": None if model.kind in ("student", "onnx") and model.training_record is None
            else len(seen[model.label]),
        }
    info = ds.describe()
    info["nonocc_masks"] = any_mask
    result = EvalResult(info, [m.identity for m in built], rows, summary, thresholds)

    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        if worst:
            used: set[str] = set()
            for model in built:
                ranked = sorted(heaps[model.label], key=lambda e: (-e[0], -e[1]))
                base = sanitize_name(model.label)
                folder_name = next(n for n in (base, *(f"{base}-{k}" for k in range(2, len(built) + 2))) if n not in used)
                used.add(folder_name)
                folder = out / "panels" / folder_name
                folder.mkdir(parents=True, exist_ok=True)
                written = []
                for rank, (score, _, name, reg, pred) in enumerate(ranked, 1):
                    sample = ds.load(name)
                    title = f"{model.label} | {name} | {reg} {rank_by} {score:.3g}"
                    path = folder / f"{rank:02d}_{sanitize_name(name)}.png"
                    write_png(path, render_panel(sample, pred, title=title))
                    written.append(str(path))
                result.panels[model.label] = written
        result.write_parquet(out / "per_image.parquet")
        text = json.dumps(result.to_json(), indent=2, default=_json_default)
        (out / "summary.json").write_text(text + "\n")
    return result


def _fill_row(row: dict, per_region: dict[str, ErrorCounts | None] | None, thresholds: tuple[float, ...]) -> dict:
    for region in REGIONS:
        c = None if per_region is None else per_region[region]
        row[f"{region}_n_px"] = None if c is None else c.n_px
        values = c.metrics() if c is not None else {}
        for m in metric_names(thresholds):
            row[f"{region}_{m}"] = values.get(m)
    return row


def _json_default(obj):
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


# ---------------------------------------------------------------------------
# Reporting


def summary_table(result: EvalResult, *, region: str | None = None, average: str | None = None):
    """A rich Table: one row per model; EPE (px), BP-X (%), D1 (%), density (%),
    images scored / empty / failed, median ms per pair.

    Defaults reproduce the benchmark's published protocol (:data:`PROTOCOLS`); the
    title names it, the headline column is marked ``*``, and a region or averaging
    that departs from it is said to in the title.
    region: ``nonocc`` or ``all``. average: ``pixel`` (pixel-weighted) or ``image`` (image-averaged).
    """
    from rich.table import Table

    protocol = result.protocol
    average = average or protocol.average
    if average not in ("pixel", "image"):
        raise ValueError(f"average must be 'pixel' or 'image', got {average!r}")
    region = region or protocol.region
    if region == "nonocc" and not result.dataset.get("nonocc_masks", True):
        region = "all"  # a folder set without masks: every labelled pixel
    if region not in REGIONS:
        raise ValueError(f"region {region!r}: choose one of {', '.join(REGIONS)}")
    where = {"nonocc": "non-occluded pixels", "all": "all pixels with ground truth"}[region]
    how = {"pixel": "pixel-weighted", "image": "image-averaged"}[average]
    follows = (region, average) == (protocol.region, protocol.average)
    note = protocol.describe() if follows else f"NOT the {protocol.describe()}"
    table = Table(title=f"{result.dataset['kind']} ({result.dataset['n_pairs']} pairs): {where}, {how}\n"
                        f"{note} (* = headline)")

    def star(name: str) -> str:
        return " *" if follows and name == protocol.metric else ""

    table.add_column("model", overflow="fold")
    table.add_column("EPE px" + star("epe_px"), justify="right")
    for t in result.thresholds_px:
        table.add_column(f"BP-{t:g} %" + star(bp_name(t)), justify="right")
    table.add_column("D1 %" + star("d1_pct"), justify="right")
    table.add_column("density %", justify="right")
    table.add_column("images", justify="right")
    table.add_column("ms/pair", justify="right")
    for m in result.models:
        s = result.summary[m["label"]]
        agg = s[region]
        cells = [_fmt(agg[f"epe_px_{average}_mean"], 3)]
        cells += [_fmt(agg[f"{bp_name(t)}_{average}_mean"], 2) for t in result.thresholds_px]
        cells += [_fmt(agg[f"d1_pct_{average}_mean"], 2), _fmt(agg[f"density_pct_{average}_mean"], 1)]
        scored = agg["n_images"] - agg["n_images_empty"] - agg["n_images_missing"]
        extra = []
        if agg["n_images_empty"]:
            extra.append(f"{agg['n_images_empty']} empty")
        if s["n_failed"]:
            extra.append(f"{s['n_failed']} failed")
        images = f"{scored}" + (f" ({', '.join(extra)})" if extra else "")
        table.add_row(m["label"], *cells, images, _fmt(s["time_ms_median"], 1))
    return table


def _fmt(v, digits: int) -> str:
    return "—" if v is None else f"{v:.{digits}f}"


# ---------------------------------------------------------------------------
# Panels


def render_panel(sample: BenchmarkSample, pred: np.ndarray, *, error_max_px: float = 4.0, title: str = "") -> np.ndarray:
    """uint8 RGB ``(H + bar, 4W, 3)``: left | ground truth | prediction | error.

    Ground truth and prediction share one colour scale (0 to the 99th
    percentile of the ground truth). The error map is ``|pred - gt|`` from 0
    (blue) to ``error_max_px`` px (red) and above; black where there is no
    ground truth, dimmed outside the non-occluded mask.
    """
    gt = sample.gt
    finite = gt[np.isfinite(gt)]
    vmax = float(np.percentile(finite, 99)) if finite.size else float(np.nanmax(np.where(np.isfinite(pred), pred, 0)))
    err = np.abs(pred.astype(np.float64) - gt)
    err_rgb = colorize_disparity(np.where(np.isfinite(gt), np.nan_to_num(err, nan=error_max_px), np.nan), error_max_px)
    if sample.nonocc is not None:
        dim = np.isfinite(gt) & ~sample.nonocc
        err_rgb[dim] = (err_rgb[dim] * 0.4).astype(np.uint8)
    tiles = [
        _label(sample.left, "left"),
        _label(colorize_disparity(gt, vmax), f"ground truth 0-{vmax:.0f} px"),
        _label(colorize_disparity(pred, vmax), "prediction"),
        _label(err_rgb, f"|error| 0-{error_max_px:g} px"),
    ]
    panel = np.hstack(tiles)
    if title:
        bar = np.zeros((28, panel.shape[1], 3), np.uint8)
        cv2.putText(bar, title, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
        panel = np.vstack([bar, panel])
    return panel


def _label(img: np.ndarray, text: str) -> np.ndarray:
    img = np.ascontiguousarray(img).copy()
    cv2.putText(img, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def write_png(path: str | Path, rgb: np.ndarray) -> Path:
    path = Path(path)
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]))
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    path.write_bytes(buf.tobytes())
    return path


__all__ = [
    "DEFAULT_MAX_DISPARITY",
    "EvalModel",
    "EvalResult",
    "ModelSpecError",
    "colorize_disparity",
    "evaluate",
    "load_model",
    "render_panel",
    "row_columns",
    "search_range",
    "summary_table",
    "unique_labels",
]
