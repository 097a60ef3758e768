"""The cost filter as a chain of blocks: capture its inputs, run blocks one at a time, swap one in."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence

import torch
from torch import nn

from stereo_data_engine.student.cost_filter import BlockIO, CostFilter
from stereo_data_engine.student.model import StudentStereo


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
