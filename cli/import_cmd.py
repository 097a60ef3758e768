"""``sde import``: other stereo sets' files converted into this project's shards (FSD's 24-bit RGB disparity, SceneFlow, Middlebury, ETH3D, KITTI)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer

from cli.console import console, fail
from stereo_data_engine.config import DEFAULTS

import_app = typer.Typer(help="Convert other stereo training sets into this project's shards (mixed in training "
                              "like curated ones).", no_args_is_help=True)

# The options every import shares, declared once.
Out = Annotated[Path, typer.Option("--out", "-o", help="Shard folder (shard-XXXXXX.tar, frames parquet, stats, "
                                                       "import.json, index.json); a re-run skips finished shards.")]
PerShard = Annotated[int, typer.Option("--per-shard", help="Pairs per shard (deterministic: shard i holds pairs "
                                                           "i*N ... in sorted order).")]
DispScale = Annotated[float, typer.Option("--disp-scale", help="disp.png steps per px; stored labels are within half "
                                                               "a step of the set's (65535 / scale px at most; larger "
                                                               "ones are no label, counted as clipped).")]
Workers = Annotated[int, typer.Option("--workers", "-j", help="Processes writing shards in parallel.")]
AsJson = Annotated[bool, typer.Option("--json", help="Print the counts as JSON on stdout.")]
PER_SHARD = 1000


@import_app.callback()
def _group() -> None:
    """Convert other stereo training sets into this project's shards."""


def _run(make_source, out: Path, per_shard: int, disp_scale: float, workers: int, as_json: bool) -> None:
    """Build the source (``make_source()``), import it, print the summary; bad folders and options fail clearly."""
    from train.datasets import DatasetError
    from train.shard_import import import_shards

    try:
        summary = import_shards(make_source(), out, per_shard=per_shard, disp_scale=disp_scale, workers=workers,
                                log=lambda m: console.print(m, highlight=False, markup=False))
    except (DatasetError, ValueError, FileNotFoundError) as exc:
        fail(str(exc))
    if as_json:
        sys.stdout.write(json.dumps(summary, indent=1) + "\n")
    else:
        console.print(f"{summary['pairs']} pairs: {summary['shards_written']} shard(s) written, "
                      f"{summary['shards_skipped']} already there; {summary['clipped']} labelled px beyond "
                      f"16 bits -> {out}", highlight=False, markup=False)


@import_app.command("fsd")
def fsd(
    root: Path = typer.Argument(..., help="FSD folder: <scene>/dataset/data/{left,right}/rgb/<id>.jpg and left/disparity/<id>.png (24-bit RGB, (R*255^2 + G*255 + B) / 1000 px)."),
    out: Out = ..., per_shard: PerShard = PER_SHARD, disp_scale: DispScale = DEFAULTS.disp_scale,
    workers: Workers = 1, as_json: AsJson = False,
) -> None:
    """Import Fast-FoundationStereo's synthetic set (FSD) as shards: released JPEG views as they are, the
    disparity decoded exactly, K from an assumed 60-degree field of view (FSD gives none), the teacher marked
    as imported ground truth, no normal check."""
    from train.fsd import FsdSource

    _run(lambda: FsdSource(root), out, per_shard, disp_scale, workers, as_json)


def _benchmark(family: str, root: Path, variant: str | None = None):
    from train.benchmark_import import BenchmarkSource

    return BenchmarkSource(family, str(root), variant)


@import_app.command("sceneflow")
def sceneflow(
    root: Path = typer.Argument(..., help="SceneFlow folder: frames_cleanpass/ (or frames_finalpass/) and disparity/, or subset folders holding them (FlyingThings3D/, Driving/, Monkaa/)."),
    frames_pass: str = typer.Option("clean", "--pass", help="Which rendering: clean (frames_cleanpass) or final (frames_finalpass)."),
    out: Out = ..., per_shard: PerShard = PER_SHARD, disp_scale: DispScale = DEFAULTS.disp_scale,
    workers: Workers = 1, as_json: AsJson = False,
) -> None:
    """Import SceneFlow (FlyingThings3D, Driving, Monkaa) as shards: PNG views, the PFM disparity, the published
    camera (focal 1050 px, 450 px for Driving's 15 mm scenes; no metric baseline)."""
    if frames_pass not in ("clean", "final"):
        fail(f"--pass {frames_pass!r}: choose clean or final")
    _run(lambda: _benchmark("sceneflow", root, frames_pass), out, per_shard, disp_scale, workers, as_json)


@import_app.command("middlebury")
def middlebury(
    root: Path = typer.Argument(..., help="Middlebury 2014 / MiddEval3 folder: the MiddEval3 root (trainingF/H/Q), one training<R> folder, or full-resolution <scene>/im0.png, im1.png, disp0GT.pfm, calib.txt."),
    resolution: str = typer.Option(..., "--resolution", help="F (full), H (half) or Q (quarter); a finer folder is downscaled when the resolution's own is missing."),
    out: Out = ..., per_shard: PerShard = PER_SHARD, disp_scale: DispScale = DEFAULTS.disp_scale,
    workers: Workers = 1, as_json: AsJson = False,
) -> None:
    """Import Middlebury 2014 training scenes as shards: PNG views, the ground truth, K and baseline from
    calib.txt (scaled to the resolution)."""
    res = resolution.strip().upper()
    if res not in ("F", "H", "Q"):
        fail(f"--resolution {resolution!r}: choose F (full), H (half) or Q (quarter)")
    _run(lambda: _benchmark("middlebury", root, res), out, per_shard, disp_scale, workers, as_json)


@import_app.command("eth3d")
def eth3d(
    root: Path = typer.Argument(..., help="ETH3D two-view folder: <scene>/im0.png, im1.png, disp0GT.pfm, calib.txt, or the release's two_view_training/ + two_view_training_gt/ (their parent)."),
    out: Out = ..., per_shard: PerShard = PER_SHARD, disp_scale: DispScale = DEFAULTS.disp_scale,
    workers: Workers = 1, as_json: AsJson = False,
) -> None:
    """Import ETH3D two-view training scenes as shards: PNG views, the ground truth, K and baseline from calib.txt."""
    _run(lambda: _benchmark("eth3d", root), out, per_shard, disp_scale, workers, as_json)


def _kitti_command(year: int):
    def command(
        root: Path = typer.Argument(..., help=f"KITTI {year} folder (or its training/): "
                                              + ("colored_0/, colored_1/, disp_occ/ (calib/ optional)" if year == 2012
                                                 else "image_2/, image_3/, disp_occ_0/ (calib_cam_to_cam/ optional)")
                                              + ", <id>_10.png."),
        out: Out = ..., per_shard: PerShard = PER_SHARD, disp_scale: DispScale = DEFAULTS.disp_scale,
        workers: Workers = 1, as_json: AsJson = False,
    ) -> None:
        _run(lambda: _benchmark(f"kitti{year}", root), out, per_shard, disp_scale, workers, as_json)

    command.__doc__ = (f"Import KITTI {year} training pairs as shards: PNG views, the sparse ground truth (disp_occ), "
                       "K and baseline from the calibration release's files when present, else an assumed "
                       "60-degree field of view.")
    return command


import_app.command("kitti2012")(_kitti_command(2012))
import_app.command("kitti2015")(_kitti_command(2015))
