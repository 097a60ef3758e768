"""Declared = imported: pyproject.toml's dependencies against what the code imports.

Read with :mod:`ast` (nothing is imported to find the imports): every
``import``/``from`` statement of ``stereo_data_engine/``, ``train/`` and
``cli/``, function-level ones included, plus the modules named by string in
``importlib.import_module``/``require``/``pytest.importorskip`` calls; the
tests' own imports for the ``test`` extra. Import names are mapped to
distributions by :func:`importlib.metadata.packages_distributions` (the
installed environment), else by name. The rules:

- every third-party module the package imports is declared, in the core
  dependencies or an extra (never only under ``test``);
- a module-level import in ``stereo_data_engine/`` or ``cli/`` is a core
  dependency, in ``train/`` core or ``train``: importing the package must
  not need an extra (an extra's package is imported where it is used, with
  an install hint);
- every core or extra dependency is imported by the package, except the
  few that fsspec loads by URL protocol (:data:`LOADED_BY_PROTOCOL`, each
  checked against fsspec's own registry);
- every ``test`` dependency is imported by the tests, and every third-party
  module a test imports is declared somewhere;
- every install hint in the code names an extra that exists.
"""

from __future__ import annotations

import ast
import functools
import importlib.metadata
import importlib.util
import re
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
OWN_PACKAGES = {"stereo_data_engine", "train", "cli", "schemas", "benchmarks", "tests"}
TEST_HELPERS = {p.stem for p in (ROOT / "tests").glob("*.py")}  # conftest, s3_server, ...
# Packages a test writes into its tmp_path and imports from there: the stand-in
# FoundationStereo checkout of tests/test_foundation_teacher.py (core/extractor.py).
TEST_HELPERS |= {"core"}
# Package code -> the sections its module-level imports may come from.
MODULE_LEVEL_SECTIONS = {"stereo_data_engine": {"core"}, "cli": {"core"}, "train": {"core", "train"}}
# Distributions the code never imports because fsspec imports them for a URL
# protocol: distribution -> a protocol whose fsspec implementation needs it.
LOADED_BY_PROTOCOL = {"s3fs": "s3", "aiohttp": "http"}
STRING_IMPORTERS = {"import_module", "importorskip", "require", "_require"}


def canonical(name: str) -> str:
    """A distribution name as PEP 503 compares them (``PuLP`` = ``pulp``, ``a_b`` = ``a-b``)."""
    return re.sub(r"[-_.]+", "-", name).lower()


def requirement_name(requirement: str) -> str:
    return canonical(re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", requirement).group(1))


def declared(project: dict) -> dict[str, set[str]]:
    """Section (``core`` or the extra's name) -> canonical distribution names;
    an extra that includes another of this project's (``stereo-data-engine[remote]``)
    adds no name of its own."""
    me = canonical(project["name"])
    sections = {"core": project.get("dependencies", [])} | project.get("optional-dependencies", {})
    return {sec: {requirement_name(r) for r in reqs} - {me} for sec, reqs in sections.items()}


def _optional(handlers: list[ast.ExceptHandler]) -> bool:
    """A ``try`` whose handlers catch ImportError: the import is optional."""
    names = set()
    for h in handlers:
        for n in ast.walk(h.type) if h.type is not None else ():
            if isinstance(n, ast.Name):
                names.add(n.id)
    return bool(names & {"ImportError", "ModuleNotFoundError", "Exception"})


class _Imports(ast.NodeVisitor):
    """Collects ``(name, line, at module level)``; "module level" is False
    inside a function or an ImportError-guarded ``try``."""

    def __init__(self):
        self.found: list[tuple[str, int, bool]] = []
        self.lazy = 0

    def _nested(self, node):
        self.lazy += 1
        self.generic_visit(node)
        self.lazy -= 1

    visit_FunctionDef = visit_AsyncFunctionDef = visit_Lambda = _nested

    def visit_Try(self, node):
        (self._nested if _optional(node.handlers) else self.generic_visit)(node)

    def visit_Import(self, node):
        self.found.extend((a.name, node.lineno, not self.lazy) for a in node.names)

    def visit_ImportFrom(self, node):
        if node.level == 0 and node.module:
            self.found.append((node.module, node.lineno, not self.lazy))

    def visit_Call(self, node):
        func = node.func
        called = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
        if called in STRING_IMPORTERS and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str):
            self.found.append((node.args[0].value, node.lineno, False))
        self.generic_visit(node)


def imports_in(files: list[Path]) -> list[tuple[str, Path, int, bool]]:
    """``(top-level module name, file, line, at module level)`` for every
    import of ``files`` (see :class:`_Imports`)."""
    out = []
    for file in files:
        visitor = _Imports()
        visitor.visit(ast.parse(file.read_text(), filename=str(file)))
        out.extend((name.split(".")[0], file, line, top) for name, line, top in visitor.found)
    return out


def third_party(found: list[tuple[str, Path, int, bool]]) -> list[tuple[str, Path, int, bool]]:
    return [f for f in found if f[0] not in sys.stdlib_module_names and f[0] not in OWN_PACKAGES
            and f[0] not in TEST_HELPERS and f[0] != "__future__"]


_DISTRIBUTIONS = importlib.metadata.packages_distributions()


def distributions_of(module: str, known: set[str]) -> set[str]:
    """Canonical names of the distributions providing import name ``module``:
    the installed ones, else a declared distribution of the same name."""
    installed = {canonical(d) for d in _DISTRIBUTIONS.get(module, [])}
    return installed or ({canonical(module)} & known)


def package_files() -> list[Path]:
    return [f for pkg in ("stereo_data_engine", "train", "cli") for f in sorted((ROOT / pkg).rglob("*.py"))]


@functools.lru_cache(maxsize=None)
def tree_imports() -> tuple[list, list]:
    """Third-party imports of the package code and of the tests (parsed once per session)."""
    return (third_party(imports_in(package_files())),
            third_party(imports_in(sorted((ROOT / "tests").glob("*.py")))))


def dependency_problems(project: dict) -> list[str]:
    """Every break of the rules (module doc) between ``project`` (pyproject's
    ``[project]`` table) and the imports of the tree, one line each."""
    sections = declared(project)
    every = set().union(*sections.values())
    shipped = set().union(*(v for k, v in sections.items() if k != "test"))
    problems = []

    used_by_package: set[str] = set()
    package_imports, test_imports = tree_imports()
    for module, file, line, at_top in package_imports:
        where = f"{file.relative_to(ROOT)}:{line}"
        dists = distributions_of(module, every)
        used_by_package |= dists
        if not dists & shipped:
            problems.append(f"{where}: imports {module!r}, which no core dependency or user extra declares"
                            + (" (only [test] does)" if dists & sections.get("test", set()) else ""))
            continue
        allowed = set().union(*(sections.get(s, set()) for s in MODULE_LEVEL_SECTIONS[file.relative_to(ROOT).parts[0]]))
        if at_top and not dists & allowed:
            problems.append(f"{where}: imports {module!r} at module level, but it is declared only in an extra "
                            f"({', '.join(s for s in sections if dists & sections[s])}): import it where it is used")
    for section, names in sections.items():
        if section == "test":
            continue
        for name in sorted(names - used_by_package - set(LOADED_BY_PROTOCOL)):
            where = "dependencies" if section == "core" else f"[{section}]"
            problems.append(f"pyproject.toml {where}: {name!r} is declared but nothing in stereo_data_engine/, "
                            "train/ or cli/ imports it")

    used_by_tests: set[str] = set()
    for module, file, line, _ in test_imports:
        dists = distributions_of(module, every)
        used_by_tests |= dists
        if not dists & every:
            problems.append(f"{file.relative_to(ROOT)}:{line}: imports {module!r}, which pyproject.toml does not declare")
    for name in sorted(sections.get("test", set()) - used_by_tests):
        problems.append(f"pyproject.toml [test]: {name!r} is declared but no test imports it")
    return problems


def test_declared_equals_imported():
    problems = dependency_problems(PROJECT)
    assert not problems, "\n".join(problems)


def _without(project: dict, name: str) -> dict:
    return {**project, "dependencies": [r for r in project["dependencies"] if requirement_name(r) != name]}


def test_the_check_fails_on_a_deleted_a_moved_and_an_unused_declaration():
    """pyproject.toml broken three ways, each caught: numpy deleted (imported
    everywhere), numpy moved to an extra (imported at module level), and a
    package that nothing imports declared."""
    deleted = dependency_problems(_without(PROJECT, "numpy"))
    assert any("imports 'numpy', which no core dependency or user extra declares" in p for p in deleted)
    extras = {**PROJECT["optional-dependencies"], "arrays": ["numpy>=1.24"]}
    moved = dependency_problems({**_without(PROJECT, "numpy"), "optional-dependencies": extras})
    assert any("imports 'numpy' at module level, but it is declared only in an extra (arrays)" in p for p in moved)
    unused = dependency_problems({**PROJECT, "dependencies": PROJECT["dependencies"] + ["tabulate>=0.9"]})
    assert "pyproject.toml dependencies: 'tabulate' is declared but nothing in stereo_data_engine/, train/ or cli/ " \
           "imports it" in unused


def test_imports_are_found_at_every_level(tmp_path):
    source = tmp_path / "example.py"
    source.write_text(
        "import numpy as np\n"
        "from pyarrow import parquet\n"
        "try:\n    import av\nexcept ImportError:\n    av = None\n"
        "def f():\n    import torch.nn\n    return importlib.import_module('onnx')\n"
        "class C:\n    def g(self):\n        pytest.importorskip('kornia.geometry')\n"
    )
    found = {(m, top) for m, _, _, top in imports_in([source])}
    assert found == {("numpy", True), ("pyarrow", True), ("av", False), ("torch", False), ("onnx", False),
                     ("kornia", False)}


@pytest.mark.parametrize("distribution, protocol", sorted(LOADED_BY_PROTOCOL.items()))
def test_packages_loaded_by_protocol_are_what_fsspec_loads(distribution, protocol):
    """The exemptions from "declared = imported" hold: fsspec's registry names
    the distribution's module for the protocol, or its implementation imports it."""
    from fsspec.registry import known_implementations

    sections = declared(PROJECT)
    assert any(distribution in names for sec, names in sections.items() if sec != "test"), distribution
    impl = known_implementations[protocol]["class"]
    module = impl.rsplit(".", 1)[0]
    provided = {canonical(d) for d in _DISTRIBUTIONS.get(module.split(".")[0], [])}
    if distribution in provided:
        return
    spec = importlib.util.find_spec(module)
    assert spec is not None and spec.origin, module
    imported = {m for m, *_ in imports_in([Path(spec.origin)])}
    assert any(distribution in distributions_of(m, {distribution}) for m in imported), (protocol, impl)


def test_install_hints_name_extras_that_exist():
    extras = set(PROJECT["optional-dependencies"])
    hint = re.compile(r"(?:stereo-data-engine|'\.)\[([a-z0-9_,-]+)\]")
    problems = []
    for file in package_files():
        for line_no, line in enumerate(file.read_text().splitlines(), 1):
            for group in hint.findall(line):
                for extra in group.split(","):
                    if extra not in extras:
                        problems.append(f"{file.relative_to(ROOT)}:{line_no}: names the extra [{extra}], "
                                        f"which pyproject.toml does not define")
    assert not problems, "\n".join(problems)


def test_a_remote_video_without_pyav_names_the_extra_that_has_it(monkeypatch):
    from stereo_data_engine.ingest.remote_decode import REMOTE_INSTALL_HINT, SourceReadError, probe_remote_video

    extra = re.search(r"\[(\w+)\]", REMOTE_INSTALL_HINT).group(1)
    assert "av" in declared(PROJECT)[extra]
    monkeypatch.setitem(sys.modules, "av", None)  # `import av` raises ImportError
    with pytest.raises(SourceReadError, match=r"^memory://clip\.mp4: a remote video needs the Python package 'av'"
                                              r".*pip install 'stereo-data-engine\[remote\]'"):
        probe_remote_video("memory://clip.mp4")
