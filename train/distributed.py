"""Devices and processes of a training run: ``--device`` resolution and torchrun's process group.

With ``WORLD_SIZE > 1`` (torchrun) the process group is initialised from the
environment (NCCL on CUDA, else gloo) and every rank gets its local GPU.
:class:`Ranks` runs the steps that are not data-parallel: on rank 0 alone, or
split across the ranks, with every rank waiting for (and seeing the failure of) the others.
"""

from __future__ import annotations

import builtins
import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from datetime import timedelta
from typing import Any, TypeVar

import torch
import torch.distributed as dist

from stereo_data_engine.label.backends.device import parse_device

from .loader import StreamState


@dataclass(frozen=True)
class DistEnv:
    """This process's place in the run: its rank among ``world_size`` and its GPU index on the node."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def resolve_device(spec: str, local_rank: int = 0, distributed: bool = False) -> torch.device:
    """``auto`` | ``cpu`` | ``cuda`` | ``cuda:N`` (the syntax of every ``--device``,
    :func:`stereo_data_engine.label.backends.device.parse_device`) -> a device that exists."""
    try:
        kind, index = parse_device(spec)
    except ValueError:
        raise ValueError(f"unknown device {spec!r}; expected auto, cpu, cuda or cuda:N") from None
    if kind == "auto":
        kind = "cuda" if torch.cuda.is_available() else "cpu"
    if kind == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise ValueError(f"device {spec!r} requested but CUDA is not available (use --device cpu)")
    if distributed:
        return torch.device("cuda", local_rank)  # torchrun: one GPU per local rank
    index = index or 0
    if index >= torch.cuda.device_count():
        raise ValueError(f"device {spec!r} requested but only {torch.cuda.device_count()} GPU(s) are visible")
    return torch.device("cuda", index)


def init_distributed(device_spec: str) -> tuple[DistEnv, torch.device]:
    """Process group from torchrun's environment when ``WORLD_SIZE > 1``."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size <= 1:
        return DistEnv(), resolve_device(device_spec)
    env = DistEnv(int(os.environ["RANK"]), world_size, int(os.environ.get("LOCAL_RANK", "0")))
    device = resolve_device(device_spec, env.local_rank, distributed=True)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return env, device


def gather_states(state: StreamState, env: DistEnv) -> list[dict]:
    """Every rank's data position, gathered (collective: every rank must call it)."""
    if not env.distributed:
        return [state.to_dict()]
    out: list[Any] = [None] * env.world_size
    dist.all_gather_object(out, state.to_dict())
    return out


T = TypeVar("T")

# How long a rank waits for the others in :class:`Ranks`. Not the process group's
# default (gloo 30 min, NCCL 10 min): rank 0 alone times every search candidate, measures
# their Δerror, prunes and exports while the others wait, which on a full-size run can take
# longer. A failed rank does not make the others wait this long: its exception is sent to
# them (:meth:`Ranks.on_every`), and torchrun ends every worker when one exits.
RANK_WAIT_TIMEOUT = timedelta(hours=12)


def _all_gather_json(value: Any, group) -> list[Any]:
    """Every rank's JSON-able ``value``, by rank (collective over ``group``; bytes in
    uint8 tensors, so no pickling)."""
    world_size = dist.get_world_size(group)
    data = torch.frombuffer(bytearray(json.dumps(value, default=str).encode()), dtype=torch.uint8)
    size = torch.tensor([data.numel()], dtype=torch.int64)
    sizes = [torch.zeros_like(size) for _ in range(world_size)]
    dist.all_gather(sizes, size, group=group)
    padded = torch.zeros(int(max(sizes)), dtype=torch.uint8)
    padded[: data.numel()] = data
    gathered = [torch.zeros_like(padded) for _ in range(world_size)]
    dist.all_gather(gathered, padded, group=group)
    return [json.loads(g[: int(n)].numpy().tobytes()) for g, n in zip(gathered, sizes)]


def _builtin_kind(exc: BaseException) -> str:
    """The nearest built-in class of ``exc`` (a ValueError subclass -> ``ValueError``)."""
    return next(c.__name__ for c in type(exc).__mro__ if c.__module__ == "builtins")


class Ranks:
    """The ranks of one run, for its steps that are not data-parallel (``sde train recipe``):
    :meth:`on_main` runs a step on rank 0 alone, :meth:`on_every` a step of which every rank
    does its own share. Both are collectives (every rank calls them, in the same order) over
    a gloo group of their own with :data:`RANK_WAIT_TIMEOUT` (gloo, so CPU tensors serve under
    NCCL too); a failure on any rank is raised on every rank, so none is left waiting.
    In one process (no torchrun) the step just runs, with no collective.
    """

    def __init__(self, env: DistEnv = DistEnv()) -> None:
        self.env = env
        self._group = dist.new_group(backend="gloo", timeout=RANK_WAIT_TIMEOUT) if env.distributed else None

    @property
    def is_main(self) -> bool:
        return self.env.is_main

    def on_every(self, work: Callable[[], T], what: str) -> list[T]:
        """``work()`` on every rank; returns every rank's result, by rank (this rank's as
        ``work`` returned it, the others' through JSON). If ``work`` raised on some rank,
        that rank re-raises its exception and the others a built-in exception of the same
        kind (ValueError, FileNotFoundError, ...; else RuntimeError) naming the rank and ``what``."""
        if not self.env.distributed:
            return [work()]
        try:
            mine, failure = work(), None
        except Exception as exc:  # sent to the other ranks first, then re-raised
            mine, failure = None, exc
        error = None if failure is None else {"kind": _builtin_kind(failure), "message": str(failure)}
        outcomes = _all_gather_json({"value": mine, "error": error}, self._group)
        if failure is not None:
            raise failure
        for rank, outcome in enumerate(outcomes):
            if outcome["error"] is not None:
                message = f"{what} failed on rank {rank}: {outcome['error']['message']}"
                try:
                    exc = getattr(builtins, outcome["error"]["kind"])(message)
                except TypeError:  # a built-in that takes more than a message (UnicodeDecodeError)
                    exc = RuntimeError(message)
                raise exc
        return [mine if rank == self.env.rank else outcome["value"] for rank, outcome in enumerate(outcomes)]

    def on_main(self, work: Callable[[], T], what: str) -> T:
        """``work()`` on rank 0 alone, the others waiting; returns its result on every rank
        (through JSON on the others) or raises its failure on every rank (see :meth:`on_every`)."""
        return self.on_every(lambda: work() if self.env.is_main else None, what)[0]

    def close(self) -> None:
        """Leave together and drop the group. A barrier last: a collective with no
        Python-owned tensors (see the end of :func:`train.distill.train`)."""
        if self._group is not None:
            dist.barrier(group=self._group)
            dist.destroy_process_group(self._group)
            self._group = None
