"""Run statistics from the frames parquet sidecars.

All numbers come from ``shard-*.frames.parquet`` read as one pyarrow dataset,
so they are the same whether the run finished or is half done (only finished
shards have sidecars).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.dataset as ds

from .writer import FRAMES_SCHEMA

# Distributions reported by `sde stats` (column, unit).
DISTRIBUTIONS = (
    ("consistent_fraction", "fraction"),
    ("valid_fraction", "fraction"),
    ("sky_fraction", "fraction"),
    ("vertical_error_px", "px"),
    ("disp_p50", "px"),
    ("teacher_ms", "ms"),
)
QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)


def read_frames(out_dir: Path, columns: list[str] | None = None) -> pa.Table:
    files = sorted(str(p) for p in Path(out_dir).glob("shard-*.frames.parquet"))
    if not files:
        raise FileNotFoundError(f"{out_dir}: no shard-*.frames.parquet files (not a curation output, or nothing finished)")
    return ds.dataset(files, schema=FRAMES_SCHEMA, format="parquet").to_table(columns=columns)


def _distribution(values: np.ndarray) -> dict | None:
    values = values[np.isfinite(values)]
    if values.size == 0:
        return None
    qs = np.quantile(values, QUANTILES)
    hist, edges = np.histogram(values, bins=10)
    return {
        "count": int(values.size),
        "mean": float(values.mean()),
        **{f"p{int(q * 100):02d}": float(v) for q, v in zip(QUANTILES, qs)},
        "histogram": {"counts": hist.tolist(), "edges": [float(e) for e in edges]},
    }


def _column(table: pa.Table, name: str, mask: np.ndarray | None = None) -> np.ndarray:
    arr = table.column(name).to_numpy(zero_copy_only=False)
    arr = np.array([np.nan if v is None else v for v in arr], dtype=np.float64) if arr.dtype == object else arr.astype(np.float64)
    return arr if mask is None else arr[mask]


def summarize(out_dir: Path) -> dict:
    """One JSON-able object: totals, rejections by reason, distributions over
    all frames that reached the masks, and per-source counts."""
    table = read_frames(out_dir)
    status = np.asarray(table.column("status").to_pylist())
    codes = table.column("reason_code").to_pylist()
    sources = table.column("source").to_pylist()
    frame_idx = np.asarray(table.column("frame_index").to_pylist())

    def by_reason(which: str) -> dict[str, int]:
        out: dict[str, int] = {}
        for s, c in zip(status, codes):
            if s == which:
                out[c] = out.get(c, 0) + 1
        return dict(sorted(out.items(), key=lambda kv: (-kv[1], kv[0])))

    measured = np.isin(status, ["kept", "rejected"])
    distributions = {}
    for name, unit in DISTRIBUTIONS:
        d = _distribution(_column(table, name, measured))
        if d is not None:
            distributions[name] = {"unit": unit, **d}
    per_source: dict[str, dict] = {}
    for src, s, fi in zip(sources, status, frame_idx):
        entry = per_source.setdefault(src, {"frames": 0, "kept": 0, "rejected": 0, "error": 0})
        if fi >= 0:
            entry["frames"] += 1
        entry[s] += 1
    total = int(np.count_nonzero(frame_idx >= 0))
    kept = int(np.count_nonzero(status == "kept"))
    return {
        "frames_total": total,
        "frames_kept": kept,
        "frames_rejected": int(np.count_nonzero(status == "rejected")),
        "frames_error": int(np.count_nonzero(status == "error")),
        "keep_rate": (kept / total) if total else None,
        "rejected_by_reason": by_reason("rejected"),
        "errors_by_reason": by_reason("error"),
        "distributions": distributions,
        "sources": per_source,
        "shards": len(list(Path(out_dir).glob("shard-*.stats.json"))),
    }
