"""Running a curation: plan, resume, run shards on workers, survive faults,
write the index.

The shard is the unit of work and of recovery. A shard is a pure function
of its plan segments and the output options, so any worker, on any attempt,
writes the same bytes: recovery is at-least-once and writes are idempotent.

**Done, failed, resume.** A shard is *done* when its ``.stats.json`` exists
and does not say ``"failed": true``. A re-run (the same command) redoes
exactly the shards that are not done: those an interrupted run left
unfinished (their partial files are removed first) and those recorded as
*failed*. Nothing else is touched.

**Faults.** Each worker is a child process (also with ``--workers 1``) that
loads its backends once and runs one shard at a time; the driver knows which
shard each worker holds, so a fault is charged to that shard only:

- the worker dies (killed, out of memory, a decoder crash) or the shard runs
  longer than ``--unit-timeout`` (the worker is killed): the shard's files
  are removed, a fresh worker is started and the shard is retried, up to
  ``--max-retries`` times;
- an upload to remote storage still fails after its in-place retries: the
  same as above;
- a shard that fails every attempt is written as a *failed* shard: an empty
  tar, one ``error`` row per planned frame with reason
  ``unit_failed: <why> after N attempts``, and stats with ``"failed": true``.
  The run finishes the other shards and exits 1; the next run retries it;
- the output medium is full (ENOSPC, EDQUOT, EFBIG): the shard's files are
  removed, the workers are stopped and the run stops with
  :class:`OutputFullError`; a re-run after freeing space finishes the rest;
- anything else raised in a worker is a bug: the run stops and re-raises it
  with the worker's traceback (never turned into error rows).

The local pool is this module; ``--executor ray`` runs the same units on a
Ray cluster (:mod:`stereo_data_engine.ray_executor`).
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import traceback
from collections import Counter, deque
from dataclasses import dataclass, field, replace
from multiprocessing.connection import wait as wait_any
from pathlib import Path
from typing import Callable, Iterable

from .backends import MONO_KINDS, SKY_KINDS, TEACHER_KINDS, build_backends, parse_spec
from .config import CurateConfig
from .conventions import SCHEMA_VERSION, FrameStatus, sample_key
from .pipeline import process_shard
from .plan import PLAN_FILE, WorkPlan, check_stored_plan, load_or_make_plan, make_plan, plan_file_bytes
from .sources import SourceSpec
from .storage import OutputStore, StorageError, UploadError, is_output_full, is_url, localize
from .writer import TMP_SUFFIX, ShardWriter, shard_paths, shard_stem

log = logging.getLogger(__name__)

INDEX_FILE = "index.json"
_OWN_FILES = re.compile(r"^(shard-\d{6}\.(tar|frames\.parquet|stats\.json)|plan\.json|index\.json)(\.tmp)?$")
# Model kinds: the only ones that use a device (and may import torch).
_MODEL_KINDS = {"teacher": ("onnx", "torch"), "mono": ("hf", "onnx"), "sky": ("hf", "onnx")}
_PATHLESS_KINDS = ("sgbm", "none", "heuristic")
_SHUTDOWN_GRACE_S = 5.0


class CurationError(RuntimeError):
    """The run stopped for a reason the user must act on (one-line message)."""


class OutputFullError(CurationError):
    """The output medium is full; free space and re-run."""


@dataclass(frozen=True)
class RunSummary:
    out_dir: Path | str
    shards_total: int
    shards_run: int
    shards_skipped: int
    frames_total: int
    frames_kept: int
    source_errors: list[dict]
    resumed: bool
    failed_shards: tuple[int, ...] = ()  # shard ids recorded as failed (retried by the next run)
    retries: int = 0  # shard attempts that failed and were retried in this run

    @property
    def exit_code(self) -> int:
        """0 only when every source could be read and every shard finished."""
        return 1 if (self.source_errors or self.failed_shards) else 0


def validate_specs(cfg: CurateConfig) -> None:
    """Fail fast on unusable backend SPECs, before planning. A remote path
    (``files:s3://...``) is checked when a worker fetches it."""
    for spec, role, kinds in ((cfg.teacher, "teacher", TEACHER_KINDS), (cfg.mono, "mono", MONO_KINDS),
                              (cfg.sky, "sky", SKY_KINDS)):
        kind, sep, arg = spec.partition(":")
        if sep and is_url(arg):
            kind = kind.strip().lower()
            if kind not in kinds or kind in _PATHLESS_KINDS:
                parse_spec(spec, role, kinds)  # raises the usual message
            continue
        parse_spec(spec, role, kinds)


def clear_output(store: OutputStore | Path) -> None:
    """``--overwrite``: remove this tool's files from OUT, and nothing else."""
    store = store if isinstance(store, OutputStore) else OutputStore(store)
    store.remove(sorted(n for n in store.list_names() if _OWN_FILES.match(n)))


def shard_file_names(shard_id: int) -> list[str]:
    """A shard's files in upload order: the stats file (done marker) last."""
    paths = shard_paths(Path("."), shard_id)
    return [paths["tar"].name, paths["frames"].name, paths["stats"].name]


def _all_shard_names(shard_id: int) -> list[str]:
    names = shard_file_names(shard_id)
    return names + [n + TMP_SUFFIX for n in names]


# ------------------------------------------------------------------ worker side
def _set_threads(threads: int) -> None:
    import cv2

    cv2.setNumThreads(threads)
    os.environ["OMP_NUM_THREADS"] = str(threads)
    if "torch" in sys.modules:
        import torch

        torch.set_num_threads(threads)


def uses_models(cfg: CurateConfig) -> bool:
    """Whether any backend is a model that runs on a device."""
    return any(
        spec.partition(":")[0].strip().lower() in _MODEL_KINDS[role]
        for role, spec in (("teacher", cfg.teacher), ("mono", cfg.mono), ("sky", cfg.sky))
    )


def gpu_count(cfg: CurateConfig) -> int:
    """CUDA devices visible, counted only when a model backend may use one
    (torch is imported for that and only then)."""
    if not uses_models(cfg) or cfg.device.strip().lower().split(":")[0] not in ("auto", "cuda"):
        return 0
    if ":" in cfg.device:  # an explicit cuda:N is the user's choice for every worker
        return 0
    try:
        import torch
    except ImportError:
        return 0
    return int(torch.cuda.device_count())


def worker_device(device: str, worker_index: int, gpus: int) -> str:
    """One GPU per local worker when several are visible (``cuda:{i % n}``);
    otherwise ``device`` unchanged."""
    if gpus > 1 and device.strip().lower() in ("auto", "cuda"):
        return f"cuda:{worker_index % gpus}"
    return device


def _localize_spec(spec: str) -> tuple[str, str | None]:
    """``files:s3://b/maps`` → (``files:/local/cache/...``, the URL)."""
    kind, sep, arg = spec.partition(":")
    if sep and arg and is_url(arg):
        return f"{kind}:{localize(arg)}", arg
    return spec, None


def build_worker_backends(cfg: CurateConfig, device: str):
    """The backends of one worker, with remote backend paths fetched into
    the local cache once. The identities keep the SPEC as the user gave it,
    so outputs do not depend on where the cache is."""
    specs = {role: _localize_spec(s) for role, s in (("teacher", cfg.teacher), ("mono", cfg.mono), ("sky", cfg.sky))}
    backends = build_backends(specs["teacher"][0], specs["mono"][0], specs["sky"][0], cfg.mono_output,
                              device=device, batch_size=cfg.batch_size, sky_label=cfg.sky_label)
    for role, original in (("teacher", cfg.teacher), ("mono", cfg.mono), ("sky", cfg.sky)):
        url = specs[role][1]
        obj = getattr(backends, role)
        if url is not None and obj is not None:
            obj.identity = replace(obj.identity, spec=original, path=url)
    return backends


class UnitRunner:
    """Runs shards in one worker (a local child process or a Ray actor):
    backends built once; shards written in place (local OUT) or staged in
    a local folder and uploaded whole (remote OUT). A task is the plan of
    one shard (:meth:`WorkPlan.for_shard`), so workers never hold the
    whole plan."""

    def __init__(self, cfg: CurateConfig, out: str, threads: int, worker_index: int = 0,
                 gpus: int = 0, staging_root: str | None = None):
        _set_threads(threads)
        self.cfg = cfg
        self.store = OutputStore(out)
        self.device = worker_device(cfg.device, worker_index, gpus)
        self.backends = build_worker_backends(cfg, self.device)
        self.staging_root = Path(staging_root or tempfile.gettempdir()) / f"sde-stage-{os.getpid()}"

    def run(self, task: WorkPlan) -> dict:
        (unit,) = task.shards
        if not self.store.remote:
            return process_shard(unit, task, self.backends, self.cfg, self.store.local)
        staging = self.staging_root / shard_stem(unit.shard_id)
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir(parents=True)
        try:
            stats = process_shard(unit, task, self.backends, self.cfg, staging)
            self.store.publish(staging, shard_file_names(unit.shard_id))
        finally:
            shutil.rmtree(staging, ignore_errors=True)
        return stats

    def run_outcome(self, task: WorkPlan) -> tuple[str, object]:
        """``("done", stats)``, ``("retry", why)`` for a failed upload,
        ``("full", why)`` for a full output medium; anything else raises."""
        try:
            return "done", self.run(task)
        except UploadError as exc:
            return "retry", f"upload failed: {exc}"
        except OSError as exc:
            if is_output_full(exc):
                return "full", f"{exc.strerror or exc} (errno {exc.errno})"
            raise


def _die_with_parent() -> None:
    """Linux: the kernel kills this worker when the driver dies, so a hung
    worker never outlives its run."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _describe(exc: BaseException) -> tuple[str, str, str]:
    """An exception as (module, class name, message): plain strings cross
    the pipe, whatever the exception holds."""
    return type(exc).__module__, type(exc).__qualname__, str(exc)


def _rebuild(described: tuple[str, str, str]) -> BaseException:
    """The worker's exception again when it is a builtin or one of this
    package's (so the CLI's handling of e.g. BackendConfigError applies),
    else a RuntimeError naming it."""
    module, name, message = described
    if module == "builtins" or module.startswith("stereo_data_engine"):
        import importlib

        cls = getattr(importlib.import_module(module), name, None)
        if isinstance(cls, type) and issubclass(cls, Exception):
            try:
                return cls(message)
            except TypeError:  # a constructor with other arguments
                pass
    return RuntimeError(f"{module}.{name}: {message}")


def worker_entry(fd: int) -> None:
    """A local worker process (started by :class:`_LocalPool` as
    ``python -c ...``, not by multiprocessing, so the caller's main module
    is never re-imported): receive the run's settings, build backends, say
    ready, run shard indices until told to stop (None) or the driver goes
    away."""
    from multiprocessing.connection import Connection

    _die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the driver's to handle
    conn = Connection(fd)
    try:
        cfg, out, threads, worker_index, gpus, staging_root = conn.recv()
        runner = UnitRunner(cfg, out, threads, worker_index, gpus, staging_root)
    except BaseException as exc:  # noqa: BLE001 - sent to the driver, which raises it
        conn.send(("init_error", None, _describe(exc), traceback.format_exc()))
        return
    conn.send(("ready", None, os.getpid(), None))
    while True:
        try:
            task = conn.recv()
        except EOFError:
            return
        if task is None:
            return
        try:
            kind, payload = runner.run_outcome(task)
        except BaseException as exc:  # noqa: BLE001 - a bug: sent to the driver, which stops the run
            conn.send(("error", None, _describe(exc), traceback.format_exc()))
            return
        conn.send((kind, None, payload, None))


class _RemoteTraceback(Exception):
    def __init__(self, tb: str):
        super().__init__(tb)
        self.tb = tb

    def __str__(self) -> str:
        return "\n\nin the worker:\n" + self.tb


# ------------------------------------------------------------------ driver side
def failed_shard_rows(plan: WorkPlan, shard_index: int, reason: str) -> list[dict]:
    """One ``error`` row per planned frame of a shard that could not be run
    (a segment of unknown length gets one row, frame_index -1)."""
    unit = plan.shards[shard_index]
    rows = []

    def row(spec: SourceSpec, key: str, frame_index: int, why: str) -> dict:
        return {"key": key, "source": spec.path, "source_name": spec.name, "shard_id": unit.shard_id,
                "frame_index": frame_index, "timestamp_s": None, "status": FrameStatus.ERROR.value,
                "reason": why, "reason_code": why.split(":", 1)[0]}

    for seg in unit.segments:
        spec = plan.sources[seg.source_index]
        if seg.error is not None:  # found when planning: keeps its own reason
            rows.append(row(spec, f"{spec.name}_source", -1, seg.error))
        elif seg.stop is None:
            rows.append(row(spec, f"{spec.name}_source", -1, reason))
        else:
            rows.extend(row(spec, sample_key(spec.name, i), i, reason) for i in seg.frame_range())
    return rows


def write_failed_shard(store: OutputStore, plan: WorkPlan, shard_index: int, why: str, attempts: int) -> dict:
    """Record a shard that failed every attempt (see the module doc)."""
    unit = plan.shards[shard_index]
    reason = f"unit_failed: {why} after {attempts} attempt{'s' if attempts != 1 else ''}"
    rows = failed_shard_rows(plan, shard_index, reason)
    sources = list(dict.fromkeys(plan.sources[s.source_index].path for s in unit.segments))
    stats = {
        "frames_kept": 0, "frames_rejected": 0,
        "frames_error": len(rows),
        "rejected_by_reason": {},
        "errors_by_reason": dict(sorted(Counter(r["reason_code"] for r in rows).items())),
        "source_errors": [{"source": s, "reason": reason} for s in sources],
        "backends": {},
        "failed": True, "failure": reason, "attempts": attempts,
    }
    staging = store.local or Path(tempfile.mkdtemp(prefix="sde-failed-"))
    try:
        with ShardWriter(staging, unit.shard_id) as writer:
            for r in rows:
                writer.add_row(r)
            stats = writer.finish(stats)
        if store.remote:
            store.publish(staging, shard_file_names(unit.shard_id))
    finally:
        if store.remote:
            shutil.rmtree(staging, ignore_errors=True)
    return stats


class ShardBook:
    """The driver's bookkeeping of one run, shared by the local pool and Ray:
    what is left, attempts per shard, results. Compact: one small dict per
    finished shard."""

    def __init__(self, plan: WorkPlan, cfg: CurateConfig, store: OutputStore, todo: list[int],
                 results: dict[int, dict], on_shard_done: Callable[[dict], None] | None):
        self.plan, self.cfg, self.store = plan, cfg, store
        self.pending: deque[int] = deque(todo)
        self.attempts: Counter = Counter()
        self.results = results  # shard index -> stats
        self.failed: list[int] = []
        self.retries = 0
        self.on_shard_done = on_shard_done

    def next(self) -> int | None:
        return self.pending.popleft() if self.pending else None

    def started(self, index: int) -> int:
        self.attempts[index] += 1
        return self.attempts[index]

    def succeeded(self, index: int, stats: dict) -> None:
        self.results[index] = stats
        if self.on_shard_done:
            self.on_shard_done(stats)

    def attempt_failed(self, index: int, why: str) -> None:
        """A fault charged to shard ``index``: clean its files, retry it, or
        record it as failed once the retries are spent."""
        sid = self.plan.shards[index].shard_id
        self.store.remove(_all_shard_names(sid))
        n = self.attempts[index]
        if n <= self.cfg.max_retries:
            self.retries += 1
            log.warning("%s: %s; retrying (attempt %d of %d)", shard_stem(sid), why, n + 1, self.cfg.max_retries + 1)
            self.pending.append(index)
            return
        log.error("%s: %s; giving up after %d attempts, its frames are recorded as errors", shard_stem(sid), why, n)
        stats = write_failed_shard(self.store, self.plan, index, why, n)
        self.failed.append(sid)
        self.succeeded(index, stats)

    def output_full(self, index: int, why: str, in_flight: Iterable[int]) -> OutputFullError:
        for i in {index, *in_flight}:
            self.store.remove(_all_shard_names(self.plan.shards[i].shard_id))
        left = len(self.pending) + len(set(in_flight) | {index})
        return OutputFullError(
            f"{self.store.where(shard_stem(self.plan.shards[index].shard_id))}: output full ({why}); "
            f"free space and re-run the same command to finish the {left} remaining shard(s)"
        )


@dataclass
class _Child:
    index: int  # worker index (GPU choice)
    process: subprocess.Popen
    conn: object
    pid: int | None = None  # set once the worker says it is ready
    ready: bool = False
    unit: int | None = None
    started_at: float = 0.0


_PROJECT_ROOT = str(Path(__file__).resolve().parents[1])
_WORKER_CODE = "import sys; from stereo_data_engine.executor import worker_entry; worker_entry(int(sys.argv[1]))"


@dataclass
class _LocalPool:
    """Worker processes supervised by the driver (see the module doc). Each
    is a fresh interpreter (``python -c``) talking over a socket pair: no
    fork (no inherited threads or locks), and no re-import of the caller's
    main module as multiprocessing's spawn would do."""

    cfg: CurateConfig
    plan: WorkPlan
    store: OutputStore
    threads: int
    gpus: int
    staging_root: str
    children: list[_Child] = field(default_factory=list)
    init_failures: int = 0

    def spawn(self, worker_index: int, send: bool = True) -> _Child:
        from multiprocessing.connection import Connection

        ours, theirs = socket.socketpair()
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (_PROJECT_ROOT, env.get("PYTHONPATH")) if p)
        # Before the interpreter starts: BLAS/OpenMP pools are sized when
        # numpy loads, too early for _set_threads.
        env.update({k: str(self.threads) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")})
        try:
            proc = subprocess.Popen([sys.executable, "-c", _WORKER_CODE, str(theirs.fileno())],
                                    pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, env=env)
        finally:
            theirs.close()
        c = _Child(worker_index, proc, Connection(ours.detach()))
        self.children.append(c)
        if send:
            self._send_settings(c)
        return c

    def _send_settings(self, c: _Child) -> None:
        c.conn.send((self.cfg, self.store.location, self.threads, c.index, self.gpus, self.staging_root))

    def kill(self, c: _Child) -> None:
        if c.process.poll() is None:
            c.process.kill()
        c.process.wait()
        c.conn.close()
        if c in self.children:
            self.children.remove(c)
        # A worker killed mid-shard leaves its staging folder behind.
        shutil.rmtree(Path(self.staging_root) / f"sde-stage-{c.process.pid}", ignore_errors=True)

    def shutdown(self) -> None:
        for c in self.children:
            try:
                c.conn.send(None)
            except OSError:
                pass
        deadline = time.monotonic() + _SHUTDOWN_GRACE_S
        for c in list(self.children):
            try:
                c.process.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
            self.kill(c)

    def run(self, book: ShardBook) -> None:
        limit = self.cfg.unit_timeout_s
        # Start every interpreter first, then hand out the settings: the
        # start-ups overlap.
        for c in [self.spawn(i, send=False) for i in range(min(self.cfg.workers, len(book.pending)))]:
            self._send_settings(c)
        while self.children:
            for c in self.children:
                if c.ready and c.unit is None:
                    index = book.next()
                    if index is not None:
                        book.started(index)
                        c.unit, c.started_at = index, time.monotonic()
                        c.conn.send(self.plan.for_shard(index))
            busy = [c for c in self.children if c.unit is not None]
            if not busy and not book.pending:
                return
            timeout = None
            if limit is not None and busy:
                timeout = max(0.0, min(c.started_at + limit for c in busy) - time.monotonic())
            ready = wait_any([c.conn for c in self.children], timeout)
            for c in list(self.children):
                if c.conn in ready:
                    try:
                        msg = c.conn.recv()
                    except (EOFError, OSError):  # the worker is gone (or closed its end: the same to us)
                        self._died(c, book)
                        continue
                    self._handle(c, msg, book)
            if limit is not None:
                now = time.monotonic()
                for c in list(self.children):
                    if c.unit is not None and now - c.started_at > limit:
                        index = c.unit
                        self.kill(c)
                        book.attempt_failed(index, f"timed out ({limit:g} s limit)")
                        self._replace(c, book)

    def _replace(self, c: _Child, book: ShardBook) -> None:
        if book.pending:
            self.spawn(c.index)

    def _stop_all(self) -> None:
        for c in list(self.children):
            self.kill(c)

    def _died(self, c: _Child, book: ShardBook) -> None:
        try:
            code = c.process.wait(_SHUTDOWN_GRACE_S)
        except subprocess.TimeoutExpired:  # closed its socket but still running: end it
            c.process.kill()
            code = c.process.wait()
        how = f"signal {signal.Signals(-code).name}" if code is not None and code < 0 else f"exit code {code}"
        index, was_ready = c.unit, c.ready
        self.kill(c)
        if index is not None:
            book.attempt_failed(index, f"worker died ({how})")
        elif not was_ready:
            self.init_failures += 1
            if self.init_failures > self.cfg.max_retries:
                raise CurationError(f"workers keep dying while loading the backends ({how}); "
                                    "check memory and the model files")
        self._replace(c, book)

    def _handle(self, c: _Child, msg: tuple, book: ShardBook) -> None:
        kind, _, payload, tb = msg
        index = c.unit
        if kind == "ready":
            c.ready, c.pid = True, payload
            self.init_failures = 0
        elif kind == "done":
            c.unit = None
            book.succeeded(index, payload)
        elif kind == "retry":
            c.unit = None
            book.attempt_failed(index, payload)
        elif kind == "full":
            in_flight = [x.unit for x in self.children if x.unit is not None and x is not c]
            self._stop_all()  # first, so no worker writes after the clean-up
            raise book.output_full(index, payload, in_flight)
        elif kind in ("init_error", "error"):
            in_flight = [x.unit for x in self.children if x.unit is not None]  # this one's included
            self._stop_all()
            for i in in_flight:
                book.store.remove(_all_shard_names(self.plan.shards[i].shard_id))
            raise _rebuild(payload) from _RemoteTraceback(tb)
        else:
            raise AssertionError(f"unknown worker message {kind!r}")


# ------------------------------------------------------------------ the run
def _load_or_make_plan(store: OutputStore, sources: list[SourceSpec], cfg: CurateConfig) -> tuple[WorkPlan, bool]:
    if not store.remote:
        return load_or_make_plan(store.local, sources, cfg)
    if store.exists(PLAN_FILE):
        stored = WorkPlan.from_json(json.loads(store.read_bytes(PLAN_FILE)))
        check_stored_plan(stored, sources, cfg, store.location)
        return stored, True
    plan = make_plan(sources, cfg)
    store.write_bytes(PLAN_FILE, plan_file_bytes(plan, cfg))
    return plan, False


def _scan_output(store: OutputStore, plan: WorkPlan) -> dict[int, dict]:
    """Stats of the shards that are done (by shard index); removes the
    files of everything else this tool wrote (partial and failed shards,
    temporary files, the index)."""
    names = store.list_names()
    stats_names = {shard_paths(Path("."), u.shard_id)["stats"].name: i for i, u in enumerate(plan.shards)}
    present = {n: i for n, i in stats_names.items() if n in names}
    done: dict[int, dict] = {}
    for name, data in store.read_many(sorted(present)).items():
        try:
            stats = json.loads(data)
        except ValueError:  # not written by this tool (stats files are written whole): redo the shard
            log.warning("%s: not valid JSON; the shard is redone", store.where(name))
            continue
        if not stats.get("failed"):
            done[present[name]] = stats
    keep = {n for i in done for n in shard_file_names(plan.shards[i].shard_id)} | {PLAN_FILE}
    store.remove(sorted(n for n in names if _OWN_FILES.match(n) and n not in keep))
    return done


def _index_entry(unit_id: int, stats: dict) -> dict:
    entry = {
        "shard_id": unit_id,
        "tar": stats["tar"],
        "frames": stats["frames"],
        "stats": shard_paths(Path("."), unit_id)["stats"].name,
        "samples": stats["samples"],
        "frames_total": stats["frames_total"],
        "bytes": stats["bytes"],
        "sha256": stats["sha256"],
    }
    if stats.get("failed"):
        entry["failed"] = True
    return entry


def build_index(plan: WorkPlan, cfg: CurateConfig, results: dict[int, dict]) -> dict:
    """``index.json``: every shard with sample count, bytes and sha256, plus
    the run's options and backends. No timestamps: identical runs give an
    identical index. Failed shards are listed with ``"failed": true``."""
    shards = [_index_entry(u.shard_id, results[i]) for i, u in enumerate(plan.shards)]
    backends = next((results[i]["backends"] for i in range(len(plan.shards)) if results[i].get("backends")), None)
    index = {
        "schema_version": SCHEMA_VERSION,
        "fingerprint": plan.fingerprint,
        "options": cfg.output_options(),
        "backends": backends,
        "num_shards": len(shards),
        "num_samples": sum(s["samples"] for s in shards),
        "num_frames": sum(s["frames_total"] for s in shards),
        "shards": shards,
    }
    failed = [s["shard_id"] for s in shards if s.get("failed")]
    if failed:
        index["failed_shards"] = failed
    return index


def write_index(out_dir: Path | str | OutputStore, plan: WorkPlan, cfg: CurateConfig,
                results: dict[int, dict] | None = None) -> dict:
    """Write ``index.json`` (reads every shard's stats when ``results`` is
    not given)."""
    store = out_dir if isinstance(out_dir, OutputStore) else OutputStore(out_dir)
    if results is None:
        names = [shard_paths(Path("."), u.shard_id)["stats"].name for u in plan.shards]
        got = store.read_many(names)
        results = {i: json.loads(got[n]) for i, n in enumerate(names)}
    index = build_index(plan, cfg, results)
    store.write_bytes(INDEX_FILE, (json.dumps(index, indent=1, sort_keys=True) + "\n").encode())
    return index


def default_threads(cfg: CurateConfig) -> int:
    return max(1, (os.cpu_count() or 1) // cfg.workers)


def run_curation(
    sources: Iterable[SourceSpec],
    cfg: CurateConfig,
    out_dir: Path | str,
    *,
    threads_per_worker: int | None = None,
    on_shard_done: Callable[[dict], None] | None = None,
    on_plan: Callable[[WorkPlan, int], None] | None = None,
) -> RunSummary:
    """Curate ``sources`` into ``out_dir`` (a folder or an fsspec URL; see
    the module doc).

    ``on_plan(plan, shards_to_run)`` and ``on_shard_done(stats)`` let the CLI
    draw progress without this module knowing about terminals. Raises
    :class:`OutputFullError` when the output medium fills,
    :class:`~stereo_data_engine.plan.PlanMismatchError` for an OUT holding
    another run, and re-raises bugs from workers."""
    validate_specs(cfg)
    if cfg.executor == "ray":
        from .ray_executor import require_ray

        require_ray()  # before anything is written: the install hint
    store = OutputStore(out_dir)
    try:
        store.makedirs()
        if cfg.overwrite:
            clear_output(store)
    except StorageError as exc:
        raise CurationError(str(exc)) from None
    sources = list(sources)
    plan, resumed = _load_or_make_plan(store, sources, cfg)
    results = _scan_output(store, plan)
    todo = [i for i in range(len(plan.shards)) if i not in results]
    if on_plan:
        on_plan(plan, len(todo))
    book = ShardBook(plan, cfg, store, todo, results, on_shard_done)
    if todo:
        if cfg.executor == "ray":
            from .ray_executor import run_on_ray

            run_on_ray(book, threads_per_worker)  # the cluster's cores, not this machine's
        else:
            threads = threads_per_worker or default_threads(cfg)
            staging_root = tempfile.mkdtemp(prefix="sde-staging-")
            pool = _LocalPool(cfg, plan, store, threads, gpu_count(cfg), staging_root)
            try:
                pool.run(book)
            finally:
                pool.shutdown()
                shutil.rmtree(staging_root, ignore_errors=True)

    index = write_index(store, plan, cfg, results)
    source_errors = [e for i in range(len(plan.shards)) for e in results[i].get("source_errors", [])]
    return RunSummary(
        out_dir=store.local if store.local is not None else store.location,
        shards_total=len(plan.shards),
        shards_run=len(todo),
        shards_skipped=len(plan.shards) - len(todo),
        frames_total=index["num_frames"],
        frames_kept=index["num_samples"],
        source_errors=source_errors,
        resumed=resumed,
        failed_shards=tuple(sorted(book.failed)),
        retries=book.retries,
    )
