"""The import structure of the code: no circles, no upward imports, one stated purpose per module, one map.

The module graph is built from the source with :mod:`ast` (nothing is imported
or run): every ``import`` and ``from ... import`` in ``stereo_data_engine/``,
``train/`` and ``cli/``, at module level or inside a function, that names a
module of this repository. ``from pkg import name`` counts as an import of
``pkg.name`` when that is a module, else of ``pkg``.

The layers, lowest first (ARCHITECTURE.md draws the same picture). A module may
import its own layer and the layers below it, never one above:

    core        conventions, map files, the student network and its checkpoint format
    places      configuration, shard writer and reader, storage, reading outputs, sources
    stages      decode, rectify, backends, mono alignment, normals, masks; synthetic scenes
    read-back   statistics, validation, the inspection panel, the HTML report
    unit        the work plan and one shard's work (pipeline, per-frame events)
    run         the run's bookkeeping, executors (local, Ray), the index, refilter, frame views
    entry       ``sde demo``
    train-base  training data, losses, metrics, benchmark readers
    train       distillation, search, pruning, evaluation, export, benchmarks
    cli         the ``sde`` command line

A new module must be placed in :data:`LAYERS` (the failure says so): where a
file sits in the data flow is a decision, not an accident. And ARCHITECTURE.md,
the map of the tree, must name it (with its one-line purpose) and name no file
that does not exist.
"""

from __future__ import annotations

import ast
import re
from fnmatch import fnmatchcase
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("stereo_data_engine", "train", "cli")

# Lowest first. Exact names win over wildcards.
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("core", (
        "stereo_data_engine", "stereo_data_engine.conventions", "stereo_data_engine.mapio",
        "stereo_data_engine.ingest", "stereo_data_engine.label", "stereo_data_engine.output",
        "stereo_data_engine.inspect", "stereo_data_engine.run",
        "stereo_data_engine.student", "stereo_data_engine.student.*",
    )),
    ("places", (
        "stereo_data_engine.config", "stereo_data_engine.gates", "stereo_data_engine.output.writer", "stereo_data_engine.output.shards",
        "stereo_data_engine.output.storage", "stereo_data_engine.output.out_lock", "stereo_data_engine.output.codecs", "stereo_data_engine.output.sample_format",
        "stereo_data_engine.ingest.sources",
        "stereo_data_engine.ingest.calibration", "stereo_data_engine.ingest.remote_sources",
    )),
    ("stages", (
        "stereo_data_engine.ingest.frames", "stereo_data_engine.ingest.decode", "stereo_data_engine.ingest.remote_decode",
        "stereo_data_engine.ingest.images", "stereo_data_engine.ingest.frame_measures",
        "stereo_data_engine.ingest.vr180", "stereo_data_engine.ingest.letterbox",
        "stereo_data_engine.ingest.shots", "stereo_data_engine.ingest.fingerprint", "stereo_data_engine.ingest.swapped_eyes",
        "stereo_data_engine.ingest.footage",
        "stereo_data_engine.ingest.rectifier", "stereo_data_engine.ingest.rectification_check", "stereo_data_engine.label.align",
        "stereo_data_engine.label.normals", "stereo_data_engine.label.planes", "stereo_data_engine.label.sky", "stereo_data_engine.label.masks",
        "stereo_data_engine.label.backends", "stereo_data_engine.label.backends.*",
        "stereo_data_engine.synthetic", "stereo_data_engine.synthetic.*",
    )),
    ("read-back", ("stereo_data_engine.inspect.stats", "stereo_data_engine.inspect.validate", "stereo_data_engine.inspect.panel",
                   "stereo_data_engine.inspect.svgplot", "stereo_data_engine.inspect.report")),
    ("unit", ("stereo_data_engine.ingest.plan", "stereo_data_engine.ingest.probe", "stereo_data_engine.run.frame_events", "stereo_data_engine.label.pipeline", "stereo_data_engine.label.eyes_mono",
              "stereo_data_engine.run.shard_runner")),
    ("run", (
        "stereo_data_engine.run.run_state", "stereo_data_engine.run.unit_runner", "stereo_data_engine.run.local_executor",
        "stereo_data_engine.run.ray_executor", "stereo_data_engine.run.index", "stereo_data_engine.run.executor",
        "stereo_data_engine.inspect.refilter", "stereo_data_engine.inspect.frame_view", "stereo_data_engine.run.dedup",
    )),
    ("entry", ("stereo_data_engine.demo",)),
    ("train-base", ("train", "train.loader", "train.augment", "train.datasets", "train.losses", "train.metrics",
                    "train.shard_index", "train.holdout")),
    ("train", ("train.*",)),
    ("cli", ("cli", "cli.*")),
)


def module_files() -> dict[str, Path]:
    """Dotted module name -> file, for every module of :data:`PACKAGES`."""
    out = {}
    for pkg in PACKAGES:
        for file in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(file.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = file
    return out


MODULES = module_files()


def _known(name: str) -> str | None:
    """The longest prefix of a dotted name that is a module of this repository."""
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        candidate = ".".join(parts[:k])
        if candidate in MODULES:
            return candidate
    return None


def imports_of(module: str) -> list[tuple[str, str, int]]:
    """``(imported module, imported name or "", line)`` for every import of a repository module."""
    file = MODULES[module]
    out = []
    for node in ast.walk(ast.parse(file.read_text(), filename=str(file))):
        if isinstance(node, ast.Import):
            out.extend((dep, "", node.lineno) for a in node.names if (dep := _known(a.name)))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".") if file.name == "__init__.py" else module.split(".")[:-1]
                base = base[: len(base) - node.level + 1]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            for a in node.names:
                if f"{prefix}.{a.name}" in MODULES:
                    out.append((f"{prefix}.{a.name}", "", node.lineno))
                elif dep := _known(prefix):
                    out.append((dep, a.name, node.lineno))
    return [(dep, name, line) for dep, name, line in out if dep != module]


GRAPH = {m: sorted({dep for dep, _, _ in imports_of(m)}) for m in MODULES}


def layer_of(module: str) -> int | None:
    for i, (_, patterns) in enumerate(LAYERS):
        if module in patterns:
            return i
    for i, (_, patterns) in enumerate(LAYERS):
        if any("*" in p and fnmatchcase(module, p) for p in patterns):
            return i
    return None


def import_cycles(graph: dict[str, list[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles = []
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(graph[root]))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, children = work[-1]
            for w in children:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(graph[w])))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    component = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        component.append(w)
                        if w == v:
                            break
                    if len(component) > 1:
                        cycles.append(sorted(component))
    return cycles


def test_the_graph_sees_the_imports():
    """The parser finds known edges (a broken parser would pass every other test)."""
    assert "stereo_data_engine.student.checkpoint" in GRAPH["stereo_data_engine.label.backends.torch_teacher"]
    assert "stereo_data_engine.label.planes" in GRAPH["stereo_data_engine.label.pipeline"]  # `from . import planes as pln`
    assert "train.search.space" in GRAPH["train.search.knapsack"]
    assert "train.loader" in GRAPH["cli.train_cmd"]
    assert import_cycles({"a": ["b"], "b": ["c"], "c": ["a"], "d": ["a"]}) == [["a", "b", "c"]]


def test_every_module_has_a_layer():
    unplaced = sorted(m for m in MODULES if layer_of(m) is None)
    assert not unplaced, (
        f"modules not placed in tests/test_layering.py LAYERS: {unplaced}; add each to the layer of the "
        "data flow it belongs to (and to ARCHITECTURE.md)"
    )


def test_nothing_imports_in_a_circle():
    cycles = import_cycles(GRAPH)
    assert not cycles, "import circles: " + "; ".join(" <-> ".join(c) for c in cycles)


def test_no_module_imports_a_higher_layer():
    upward = []
    for module in MODULES:
        mine = layer_of(module)
        for dep, line in sorted({(dep, line) for dep, _, line in imports_of(module)}):
            theirs = layer_of(dep)
            if mine is not None and theirs is not None and theirs > mine:
                upward.append(f"{module} ({LAYERS[mine][0]}) imports {dep} ({LAYERS[theirs][0]}) "
                              f"at {MODULES[module].relative_to(ROOT)}:{line}")
    assert not upward, "upward imports:\n" + "\n".join(upward)


def test_no_private_name_crosses_modules():
    """``from x import _name`` across modules means ``_name`` is not private after all."""
    crossing = [
        f"{module} imports {dep}.{name} at {MODULES[module].relative_to(ROOT)}:{line}"
        for module in MODULES
        for dep, name, line in imports_of(module)
        if name.startswith("_")
    ]
    assert not crossing, "\n".join(crossing)


@pytest.mark.parametrize("module", sorted(MODULES))
def test_every_module_states_its_purpose(module):
    """A module docstring whose first line is a statement of what the module is for."""
    file = MODULES[module]
    doc = ast.get_docstring(ast.parse(file.read_text()))
    assert doc, f"{file.relative_to(ROOT)} has no module docstring"
    first = doc.strip().splitlines()[0]
    assert len(first.split()) >= 4, f"{file.relative_to(ROOT)}: first docstring line {first!r} does not state a purpose"


ARCHITECTURE = ROOT / "ARCHITECTURE.md"


def _doc_name(module: str) -> str:
    """How ARCHITECTURE.md names a module: curation files relative to ``stereo_data_engine/``
    (``pipeline.py``, ``backends/sgbm.py``), the others from the repository root
    (``train/search/run.py``); a package by its folder (``backends/``)."""
    rel = MODULES[module].relative_to(ROOT)
    if rel.parts[0] == "stereo_data_engine":
        rel = rel.relative_to("stereo_data_engine")
    if rel.name == "__init__.py":
        return rel.parent.as_posix() + "/" if rel.parent.parts else ""
    return rel.as_posix()


def test_architecture_md_is_the_map_of_the_tree():
    """ARCHITECTURE.md names every module (its one-line purpose is there) and only files that exist."""
    text = ARCHITECTURE.read_text()
    missing = sorted(
        name for m in MODULES
        if (name := _doc_name(m))
        and not re.search(rf"(?<![\w/]){re.escape(name)}" + ("" if name.endswith("/") else r"(?![\w/])"), text)
    )
    assert not missing, f"ARCHITECTURE.md does not name: {missing}"
    named = set(re.findall(r"(?<![\w/.])((?:[\w]+/)*\w+\.py)\b", text))
    ghosts = sorted(n for n in named if not (ROOT / n).is_file() and not (ROOT / "stereo_data_engine" / n).is_file())
    assert not ghosts, f"ARCHITECTURE.md names files that do not exist: {ghosts}"


def test_architecture_md_draws_the_layers_of_this_test():
    """The diagram's curation rows list exactly the modules :data:`LAYERS` puts in each layer."""
    text = ARCHITECTURE.read_text()
    for name, patterns in LAYERS:
        if not all(p == "stereo_data_engine" or p.startswith("stereo_data_engine.") for p in patterns):
            continue
        row = re.search(rf"^\s+{re.escape(name)}\s+(.+)$", text, re.M)
        assert row, f"ARCHITECTURE.md has no '{name}' row in its layer diagram"
        drawn = {w.rstrip("/") for w in re.split(r"[,\s]+", row.group(1)) if w and w not in ("top", "bottom")}
        wanted = {p.removeprefix("stereo_data_engine.") for p in patterns if "*" not in p and p != "stereo_data_engine"}
        assert drawn == wanted, f"layer {name}: ARCHITECTURE.md draws {sorted(drawn)}, LAYERS has {sorted(wanted)}"
