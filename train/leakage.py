"""The leakage guard: a model evaluated zero-shot on a benchmark must not have trained on its frames.

``sde import middlebury|eth3d|kitti2012|kitti2015|sceneflow|fsd`` names every
imported sample's source ``<family>/<name>``, ``name`` being the pair's name in
that benchmark's reader (:mod:`train.datasets`). A training run reads the
sources of its shards (:mod:`train.shard_index`, no image decoded) and

- says loudly which benchmarks' frames it trains on (:func:`leakage_warnings`),
  and which sources its validation shares with its training;
- keeps the record (:func:`training_record`) as ``training_data.json`` in the
  run and in every student checkpoint it writes (a fine-tune from ``--init``
  adds its init's record to its own).

``sde export`` copies it into the ONNX file's metadata. ``sde eval`` then refuses to score a checkpoint on pairs it was trained on
(:func:`seen_pairs`), unless ``--allow-seen`` is given, and the summary says so
(the numbers are then not zero-shot).
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

from .shard_index import FrameRef

RECORD_FILE = "training_data.json"
ONNX_RECORD_KEY = "sde.training_data"  # the record in an exported ONNX file's metadata_props (sde export)
# The families ``sde import`` writes (``source = family/name``); all but FSD are evaluation benchmarks.
IMPORTED_FAMILIES = ("fsd", "sceneflow", "middlebury", "eth3d", "kitti2012", "kitti2015")
BENCHMARK_FAMILIES = ("sceneflow", "middlebury", "eth3d", "kitti2012", "kitti2015")


def family_of(source: str) -> tuple[str, str] | None:
    """``"middlebury/Adirondack"`` -> ``("middlebury", "Adirondack")``; None for a curated source."""
    family, sep, name = source.partition("/")
    return (family, name) if sep and family in IMPORTED_FAMILIES and name else None


def dataset_family(kind: str) -> str | None:
    """A benchmark reader's kind (``middlebury-H``, ``eth3d``, ``folder``...) -> its family (None: no family)."""
    family = kind.split("-", 1)[0].lower()
    return family if family in BENCHMARK_FAMILIES else None


def training_record(train: dict[str, list[FrameRef]], val: dict[str, list[FrameRef]] | None = None,
                    inherited: dict | None = None) -> dict:
    """What a run trains on, as stored in ``training_data.json``::

        {"frames": N, "sources": N, "shards": N,
         "benchmark_pairs": {family: [names]},   # benchmark pairs trained on (sorted)
         "imported_frames": {family: N},
         "val_shared_sources": [sources],        # sources in both training and validation
         "inherited": [records of --init]}
    """
    refs = [ref for refs in train.values() for ref in refs]
    sources = {ref.source for ref in refs}
    pairs: dict[str, set[str]] = {}
    imported: Counter = Counter()
    for ref in refs:
        found = family_of(ref.source)
        if found is None:
            continue
        imported[found[0]] += 1
        if found[0] in BENCHMARK_FAMILIES:
            pairs.setdefault(found[0], set()).add(found[1])
    shared = sorted(sources & {ref.source for refs in (val or {}).values() for ref in refs})
    record = {"frames": len(refs), "sources": len(sources), "shards": len(train),
              "benchmark_pairs": {f: sorted(v) for f, v in sorted(pairs.items())},
              "imported_frames": dict(sorted(imported.items())), "val_shared_sources": shared[:1000],
              "val_shared_sources_total": len(shared), "inherited": []}
    if inherited:
        record["inherited"] = [inherited]
    return record


def all_benchmark_pairs(record: dict) -> dict[str, set[str]]:
    """Benchmark pairs of a record and of every record it inherits."""
    out: dict[str, set[str]] = {}
    for family, names in record.get("benchmark_pairs", {}).items():
        out.setdefault(family, set()).update(names)
    for parent in record.get("inherited", []):
        for family, names in all_benchmark_pairs(parent).items():
            out.setdefault(family, set()).update(names)
    return out


def leakage_warnings(record: dict) -> list[str]:
    """The loud lines a run prints (and keeps in its summary) about its data."""
    out = []
    for family, names in sorted(record.get("benchmark_pairs", {}).items()):
        out.append(f"warning: the training shards hold {len(names)} {family} pair(s) "
                   f"({', '.join(names[:4])}{', ...' if len(names) > 4 else ''}): results on {family} are NOT "
                   f"zero-shot; `sde eval` refuses this model on those pairs unless --allow-seen")
    shared = record.get("val_shared_sources_total", 0)
    if shared:
        out.append(f"warning: {shared} source(s) feed both training and validation (e.g. "
                   f"{record['val_shared_sources'][0]}): the held-out error measures seen footage; use "
                   "--val-split source (or shot) or --val-shards from other sources")
    return out


def read_record(checkpoint: str | Path) -> dict | None:
    """The training record of a student checkpoint folder, or of an ONNX file exported from
    one (None: none kept, e.g. an older run or another project's model)."""
    path = Path(checkpoint)
    if path.suffix.lower() == ".onnx" and path.is_file():
        import onnx

        props = {p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props}
        return json.loads(props[ONNX_RECORD_KEY]) if ONNX_RECORD_KEY in props else None
    path = path / RECORD_FILE
    return json.loads(path.read_text()) if path.is_file() else None


def write_record(folder: str | Path, record: dict) -> Path:
    path = Path(folder) / RECORD_FILE
    path.write_text(json.dumps(record, indent=1) + "\n")
    return path


def seen_pairs(record: dict | None, dataset_kind: str, names: list[str]) -> list[str]:
    """The pairs of a benchmark (``dataset_kind``, pair ``names``) that a model with
    training record ``record`` was trained on (empty: zero-shot on these pairs)."""
    family = dataset_family(dataset_kind)
    if record is None or family is None:
        return []
    trained = all_benchmark_pairs(record).get(family, set())
    return [n for n in names if n in trained]


__all__ = ["BENCHMARK_FAMILIES", "IMPORTED_FAMILIES", "ONNX_RECORD_KEY", "RECORD_FILE", "dataset_family", "family_of",
           "leakage_warnings", "read_record", "seen_pairs", "training_record", "write_record"]
