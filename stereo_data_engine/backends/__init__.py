"""Backend SPEC strings → backend objects.

SPECs are the one place strings select classes, and they stay flat:
``KIND`` or ``KIND:PATH``.

- teacher: ``sgbm`` (default, embedded), ``files:DIR``
- mono:    ``none`` (default: the normal check is skipped), ``files:DIR``
- sky:     ``heuristic`` (default, embedded), ``files:DIR``, ``none``

Builders raise :class:`BackendConfigError` with a one-line message when a
SPEC cannot be used, before any frame is processed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .base import (
    BackendConfigError,
    BackendError,
    BackendIdentity,
    FrameRef,
    MonoDepth,
    MonoOutput,
    SkySegmenter,
    Teacher,
    TeacherOutput,
)

__all__ = [
    "BackendConfigError",
    "BackendError",
    "BackendIdentity",
    "Backends",
    "FrameRef",
    "MonoOutput",
    "TeacherOutput",
    "build_backends",
    "parse_spec",
]

TEACHER_KINDS = ("sgbm", "files")
MONO_KINDS = ("none", "files")
SKY_KINDS = ("heuristic", "files", "none")


def parse_spec(spec: str, role: str, kinds: tuple[str, ...]) -> tuple[str, str | None]:
    """``"files:/a/b"`` → ``("files", "/a/b")``; checks the kind and that
    kinds which need a path have one."""
    kind, sep, arg = spec.partition(":")
    kind = kind.strip().lower()
    if kind not in kinds:
        raise BackendConfigError(f"--{role} {spec!r}: unknown backend {kind!r} (choose from {', '.join(kinds)})")
    if kind == "files":
        if not arg:
            raise BackendConfigError(f"--{role} {spec!r}: files: needs a folder, e.g. files:/data/{role}")
        if not Path(arg).is_dir():
            raise BackendConfigError(f"--{role} {spec!r}: folder {arg} does not exist")
    elif sep:
        raise BackendConfigError(f"--{role} {spec!r}: backend {kind!r} takes no path")
    return kind, (arg or None)


class _NoSky:
    identity = BackendIdentity(kind="none", spec="none")

    def __call__(self, left, disparity, *, ref):  # noqa: ARG002 - protocol signature
        import numpy as np

        return np.zeros(left.shape[:2], dtype=bool)


@dataclass
class Backends:
    """The three models of a worker, built once and reused for every frame."""

    teacher: Teacher
    mono: MonoDepth | None
    sky: SkySegmenter

    def identities(self) -> dict:
        return {
            "teacher": self.teacher.identity.to_json(),
            "mono": self.mono.identity.to_json() if self.mono is not None else {"kind": "none", "spec": "none"},
            "sky": self.sky.identity.to_json(),
        }


def build_teacher(spec: str) -> Teacher:
    kind, arg = parse_spec(spec, "teacher", TEACHER_KINDS)
    if kind == "sgbm":
        from .sgbm import SGBMTeacher

        return SGBMTeacher()
    from .files import FilesTeacher

    return FilesTeacher(arg)


def build_mono(spec: str, output: str = "depth") -> MonoDepth | None:
    kind, arg = parse_spec(spec, "mono", MONO_KINDS)
    if kind == "none":
        return None
    from .files import FilesMono

    return FilesMono(arg, output=output)


def build_sky(spec: str) -> SkySegmenter:
    kind, arg = parse_spec(spec, "sky", SKY_KINDS)
    if kind == "none":
        return _NoSky()
    if kind == "heuristic":
        from .sky_heuristic import HeuristicSky

        return HeuristicSky()
    from .files import FilesSky

    return FilesSky(arg)


def build_backends(teacher: str, mono: str, sky: str, mono_output: str = "depth") -> Backends:
    return Backends(build_teacher(teacher), build_mono(mono, mono_output), build_sky(sky))
