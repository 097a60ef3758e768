"""Selection: the exact multiple-choice knapsack (one candidate per block, least ΣΔerror under a ΣΔtime budget) and its Pareto front."""

from __future__ import annotations

import contextlib
import math
import os
import sys
import tempfile
from dataclasses import dataclass

import numpy as np

from .space import REFERENCE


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


# A debugging line the HiGHS build inside SciPy writes to the process's stderr now and then,
# whatever its output options say (ERGO-Code/HiGHS's, seen by jump-dev/HiGHS.jl#312 too).
_HIGHS_CHATTER = b"HighsMipSolverData::transformNewIntegerFeasibleSolution tmpSolver.run();"


@contextlib.contextmanager
def _without_highs_chatter():
    """Capture file descriptor 2 during a solve and write back everything but :data:`_HIGHS_CHATTER`
    (nothing else is lost, the order within the solve is kept)."""
    try:
        fd = sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):  # no real stderr (captured by a test runner): nothing to clean
        yield
        return
    sys.stderr.flush()
    saved = os.dup(fd)
    with tempfile.TemporaryFile() as capture:
        os.dup2(capture.fileno(), fd)
        try:
            yield
        finally:
            os.dup2(saved, fd)
            os.close(saved)
            capture.seek(0)
            kept = [line for line in capture.read().splitlines(keepends=True) if line.strip() != _HIGHS_CHATTER]
            if kept:
                os.write(fd, b"".join(kept))


def _solve(cost, weight, member, budget, error_cap=None, objective="error"):
    """HiGHS through ``scipy.optimize.milp`` (in-process), with a zero optimality gap.

    Exact at a zero gap on integer weights. Its cross-check is brute-force
    enumeration of whole programs and of the Pareto front (tests/test_search.py),
    which a second solver would not add to."""
    from scipy.optimize import Bounds, LinearConstraint, milp

    weight = weight.astype(float)
    constraints = [LinearConstraint(member, 1.0, 1.0), LinearConstraint(weight[None], -np.inf, float(budget))]
    if error_cap is not None:
        constraints.append(LinearConstraint(cost[None], -np.inf, error_cap))
    with _without_highs_chatter():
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




def _selection(rows, blocks, cost, weight, x, budget_ms: float) -> Selection:
    choice = [None] * len(blocks)
    for j in np.flatnonzero(x):
        choice[blocks.index(int(rows[j]["block"]))] = rows[j]["name"]
    if any(c is None for c in choice) or int(x.sum()) != len(blocks):
        raise RuntimeError("the solver returned an invalid assignment")
    delta_time = float(sum(float(rows[j]["delta_time_ms"]) for j in np.flatnonzero(x)))
    return Selection(tuple(blocks), tuple(choice), float(cost[x].sum()), delta_time, float(budget_ms))


def select_architecture(table, budget_ms: float, *, num_blocks: int | None = None) -> Selection:
    """Exact multiple-choice knapsack: one candidate per block, minimum ΣΔerror subject
    to ΣΔtime ≤ ``budget_ms`` (negative = must be that much faster than the reference).

    ``table``: rows (dicts or a pyarrow Table) with ``block``, ``name``,
    ``delta_error``, ``delta_time_ms``; every block gets the zero-Δ ``"reference"``
    candidate if the table lacks it (and every block in ``range(num_blocks)``
    appears). Ties in Δerror go to the faster architecture (a second, lexicographic
    solve). Δtime is constrained at :data:`TIME_RESOLUTION_MS` (1 µs). Solved by
    HiGHS (``scipy.optimize.milp``).

    Raises :class:`InfeasibleBudget` naming the minimum achievable ΣΔtime.
    """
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
    x = _solve(cost, weight, member, budget)
    if x is None:
        raise RuntimeError(f"the solver failed on a feasible program (budget {budget_ms} ms)")
    best_error = float(cost[x].sum())
    # Lexicographic tie-break: among the least-error choices, the fastest.
    cap = best_error + 1e-9 * max(1.0, abs(best_error))
    x2 = _solve(cost, weight, member, budget, error_cap=cap, objective="time")
    if x2 is not None and float(cost[x2].sum()) <= cap and int(weight[x2].sum()) <= budget:
        x = x2
    if int(weight[x].sum()) > budget:
        raise RuntimeError("the solver returned an assignment over the budget")
    return _selection(rows, blocks, cost, weight, x, budget_ms)


def pareto_front(table, *, num_blocks: int | None = None, max_points: int = 1000) -> list[Selection]:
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
            sel = select_architecture(rows, budget, num_blocks=num_blocks)
        except InfeasibleBudget:
            break
        points.append(sel)
        used = sum(round(float(r["delta_time_ms"]) / TIME_RESOLUTION_MS)
                   for r in rows for b, n in zip(sel.blocks, sel.choice) if r["block"] == b and r["name"] == n)
        budget = (used - 1) * TIME_RESOLUTION_MS
    return points
