"""Latency, throughput and memory of several stereo models in one run (``sde bench``).

Every MODEL (:func:`train.evaluate.load_model`: a student checkpoint, an
``.onnx`` export, ``sgbm`` or any teacher SPEC) is timed end to end on the
same rendered synthetic stereo pair at the requested size: uint8 RGB in,
float32 disparity on the host out (host↔device copies included, as a caller
sees it). Torch models on CUDA are also timed with CUDA events around each call
(``gpu_ms_median``); every row says where it was timed (``timed_on``: a CPU
timing is labelled CPU).

Procedure, chosen so that *ratios* between models are meaningful on a noisy
machine:

1. each model is loaded and warmed up (``warmup`` calls, not timed) one after
   the other, which is also when its memory is measured;
2. the timed calls are **interleaved**: round ``r`` times one call of every
   model, for ``repeats`` rounds, so a load spike on the machine hits all
   models alike instead of one.

Reported per model: latency in ms per call of ``batch`` pairs (median, p90
-- linear interpolation --, mean, min), throughput in pairs/s (``batch *
repeats / total timed seconds``), and peak memory in MiB:

- ``cuda_allocated``: a torch model on CUDA: peak of
  ``torch.cuda.max_memory_allocated`` during load + warm-up, over what was
  allocated before (weights + activations; the caching allocator's reserve is
  not counted);
- ``rss_growth``: a model on the CPU: peak resident set size of the process
  during load + warm-up (sampled every 2 ms) over the RSS just before loading.
  An approximation (the allocator may reuse memory freed by earlier models);
- ``None``: not measurable here (onnxruntime on CUDA).
"""

from __future__ import annotations

import os
import platform
import threading
import time
from dataclasses import asdict, dataclass, field
from typing import Sequence

import numpy as np

from .evaluate import EvalModel, load_model, unique_labels

MIN_SIZE = 32


@dataclass
class BenchRow:
    """One model's numbers. Latencies in ms per call (one call = ``batch`` pairs)."""

    label: str
    kind: str
    latency_ms_median: float
    latency_ms_p90: float
    latency_ms_mean: float
    latency_ms_min: float
    throughput_pairs_per_s: float
    peak_memory_mib: float | None
    memory_kind: str | None
    load_seconds: float
    runs: int
    identity: dict = field(default_factory=dict)
    timed_on: str = "CPU"  # "CPU", "CUDA (autocast)", "CUDA (fp32)" or "CUDA": a CPU timing says so
    gpu_ms_median: float | None = None  # CUDA events around each call (torch models on CUDA)


@dataclass
class BenchReport:
    height: int
    width: int
    batch: int
    device: str
    iters: int | None
    warmup: int
    repeats: int
    rows: list[BenchRow]
    host: dict

    def to_json(self) -> dict:
        d = asdict(self)
        d["timing"] = "interleaved rounds after sequential warm-up; latency per call of `batch` pairs"
        return d

    def table(self):
        """A rich Table, one row per model; ``x first`` is the median latency
        relative to the first model's."""
        from rich.table import Table

        it = "config default" if self.iters is None else str(self.iters)
        where = sorted({r.timed_on for r in self.rows})
        table = Table(
            title=f"{self.width}x{self.height}, batch {self.batch}, device {self.device}, iters {it}, "
            f"{self.repeats} interleaved rounds after {self.warmup} warm-up calls; timed on {', '.join(where)}"
        )
        for name, justify in (("model", "left"), ("kind", "left"), ("timed on", "left"), ("median ms", "right"),
                              ("p90 ms", "right"), ("GPU ms", "right"), ("pairs/s", "right"), ("x first", "right"),
                              ("peak MiB", "right")):
            table.add_column(name, justify=justify, overflow="fold")
        first = self.rows[0].latency_ms_median if self.rows else None
        for r in self.rows:
            mem = "—" if r.peak_memory_mib is None else f"{r.peak_memory_mib:.0f} ({_MEM_SHORT[r.memory_kind]})"
            ratio = r.latency_ms_median / first if first else float("nan")
            gpu = "—" if r.gpu_ms_median is None else f"{r.gpu_ms_median:.1f}"
            table.add_row(r.label, r.kind, r.timed_on, f"{r.latency_ms_median:.1f}", f"{r.latency_ms_p90:.1f}", gpu,
                          f"{r.throughput_pairs_per_s:.2f}", f"{ratio:.2f}", mem)
        return table


_MEM_SHORT = {"cuda_allocated": "cuda", "rss_growth": "rss", None: ""}


def bench(
    models: Sequence[str] | Sequence[EvalModel],
    *,
    height: int,
    width: int,
    device: str = "auto",
    iters: int | None = None,
    amp: bool = False,
    batch: int = 1,
    warmup: int = 3,
    repeats: int = 10,
    max_disparity: float | None = None,
) -> BenchReport:
    """Time ``models`` at ``height × width`` (px) in one interleaved run.

    Args:
        models: MODEL arguments (or built :class:`~train.evaluate.EvalModel`).
        height, width: input size in px (>= 32 each).
        device: ``auto`` | ``cpu`` | ``cuda`` | ``cuda:N`` for model kinds.
        iters: refinement iterations of student checkpoints (None: config's).
        amp: autocast for student checkpoints on CUDA.
        batch: pairs per call (batched for torch/onnx; a loop for SGBM).
        warmup: untimed calls per model before timing (>= 0).
        repeats: timed calls per model (>= 1).
        max_disparity: SGBM's search range (px; default 256, capped by the width).
    """
    for name, value, low in (("height", height, MIN_SIZE), ("width", width, MIN_SIZE), ("batch", batch, 1),
                             ("warmup", warmup, 0), ("repeats", repeats, 1)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
    if iters is not None and (isinstance(iters, bool) or not isinstance(iters, int) or iters < 0):
        raise ValueError(f"iters must be an int >= 0 or None, got {iters!r}")
    models = list(models)
    if not models:
        raise ValueError("no MODEL to benchmark")
    if not (all(isinstance(m, str) for m in models) or all(isinstance(m, EvalModel) for m in models)):
        raise TypeError("models must all be MODEL strings or all EvalModel objects")

    from stereo_data_engine.synthetic import default_scene, render_frame

    frame = render_frame(default_scene(width, height, seed=0, subtitle=False), 0.0)
    lefts, rights = [frame.left] * batch, [frame.right] * batch
    names = [f"bench-{i}" for i in range(batch)]

    torch = _torch_if_loaded()
    built: list[EvalModel] = []
    memory: list[tuple[float | None, str | None]] = []
    load_seconds: list[float] = []
    labels = unique_labels([m if isinstance(m, str) else m.label for m in models])
    for m, label in zip(models, labels):
        meter = _MemoryMeter()
        meter.start()
        t0 = time.perf_counter()
        model = load_model(m, device=device, iters=iters, amp=amp, batch_size=batch, label=label) if isinstance(m, str) else m
        load_seconds.append(time.perf_counter() - t0)
        for _ in range(warmup):
            model.predict_batch(lefts, rights, names=names, max_disparity=max_disparity)
        memory.append(meter.stop(model))
        built.append(model)

    times: list[list[float]] = [[] for _ in built]
    gpu_times: list[list[float]] = [[] for _ in built]
    on_cuda = [_where(m) == "cuda-torch" for m in built]
    for _ in range(repeats):
        for i, model in enumerate(built):
            events = None
            if on_cuda[i]:  # CUDA events on the model's stream; the host copy of the result syncs
                events = (torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True))
                events[0].record()
            t0 = time.perf_counter()
            out = model.predict_batch(lefts, rights, names=names, max_disparity=max_disparity)
            times[i].append(time.perf_counter() - t0)
            if events is not None:
                events[1].record()
                events[1].synchronize()
                gpu_times[i].append(events[0].elapsed_time(events[1]))
            if len(out) != batch or out[0].shape != (height, width):
                raise RuntimeError(f"{model.label}: returned {len(out)} maps of {out[0].shape} for {batch} pairs of {(height, width)}")

    rows = []
    for model, t, g, cuda, (mem, kind), load_s in zip(built, times, gpu_times, on_cuda, memory, load_seconds):
        ms = np.asarray(t) * 1000.0
        if cuda:
            timed_on = f"CUDA ({'autocast' if model.params.get('amp') else 'fp32'})"
        else:
            timed_on = "CUDA" if _where(model) == "cuda-other" else "CPU"
        rows.append(BenchRow(
            label=model.label, kind=model.kind,
            latency_ms_median=float(np.median(ms)), latency_ms_p90=float(np.percentile(ms, 90)),
            latency_ms_mean=float(ms.mean()), latency_ms_min=float(ms.min()),
            throughput_pairs_per_s=batch * len(t) / float(sum(t)),
            peak_memory_mib=mem, memory_kind=kind, load_seconds=round(load_s, 3), runs=len(t),
            identity=model.identity, timed_on=timed_on, gpu_ms_median=float(np.median(g)) if g else None,
        ))
    host = {
        "python": platform.python_version(), "machine": platform.machine(), "cpu_count": os.cpu_count(),
        "torch": getattr(torch, "__version__", None),
        "torch_threads": torch.get_num_threads() if torch is not None else None,
        "cuda_device": torch.cuda.get_device_name() if torch is not None and torch.cuda.is_available() else None,
    }
    return BenchReport(height, width, batch, device, iters, warmup, repeats, rows, host)


def _torch_if_loaded():
    try:
        import torch
    except ImportError:
        return None
    return torch


class _MemoryMeter:
    """Peak memory of one model's load + warm-up (see the module docstring)."""

    def __init__(self) -> None:
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._base_rss = self._peak_rss = None
        self._cuda = None
        self._cuda_base = 0

    def start(self) -> None:
        torch = _torch_if_loaded()
        if torch is not None and torch.cuda.is_available():
            self._cuda = torch.cuda
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            self._cuda_base = torch.cuda.memory_allocated()
        rss = _rss_bytes()
        if rss is not None:
            self._base_rss = self._peak_rss = rss
            self._thread = threading.Thread(target=self._sample, daemon=True)
            self._thread.start()

    def _sample(self) -> None:
        while not self._stop.wait(0.002):
            rss = _rss_bytes()
            if rss is not None and rss > self._peak_rss:
                self._peak_rss = rss

    def stop(self, model: EvalModel) -> tuple[float | None, str | None]:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        rss = _rss_bytes()
        if rss is not None and self._peak_rss is not None:
            self._peak_rss = max(self._peak_rss, rss)
        where = _where(model)
        if where == "cuda-torch" and self._cuda is not None:
            self._cuda.synchronize()
            return (self._cuda.max_memory_allocated() - self._cuda_base) / 2**20, "cuda_allocated"
        if where == "cuda-other":
            return None, None
        if self._base_rss is None:
            return None, None
        return max(0, self._peak_rss - self._base_rss) / 2**20, "rss_growth"


def _where(model: EvalModel) -> str:
    params = model.backend.identity.params or {}
    device = str(params.get("device", "cpu"))
    if model.kind == "student" or model.backend.identity.kind == "torch":
        return "cuda-torch" if device.startswith("cuda") else "cpu"
    providers = params.get("providers") or []
    if any("CUDA" in str(p) or "Tensorrt" in str(p) for p in providers):
        return "cuda-other"
    return "cpu"


def _rss_bytes() -> int | None:
    """Resident set size of this process (Linux ``/proc/self/statm``), else None."""
    try:
        with open("/proc/self/statm", "rb") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return None


__all__ = ["BenchReport", "BenchRow", "bench"]
