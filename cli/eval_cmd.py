"""``sde eval``, ``sde export``, ``sde bench``: typer command functions.

Thin: options map onto :func:`train.evaluate.evaluate`,
:func:`train.export.export_onnx` and :func:`train.bench.bench`. Registered
in :mod:`cli.main` as::

    app.command("eval")(eval_cmd)
    app.command("export")(export_cmd)
    app.command("bench")(bench_cmd)

Exit codes: 0 success; 1 the run finished but something failed (a model
failed on some pairs, the export parity check failed); 2 unusable options or
inputs.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import List, Optional

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from cli.console import console, fail, out_console


_MODEL_HELP = (
    "Models to compare: a student checkpoint folder (config.json + model.safetensors), an .onnx file "
    "(e.g. from `sde export`), or a curation teacher SPEC: sgbm | onnx:FILE | torch:CKPT | files:DIR "
    "(precomputed maps named after each pair)."
)
_DEVICE_HELP = "Where model backends run: auto, cpu, cuda or cuda:N (auto: the GPU when there is one)."


def _user_errors() -> tuple[type[BaseException], ...]:
    from stereo_data_engine.label.backends import BackendConfigError, BackendError
    from stereo_data_engine.mapio import MapFormatError
    from stereo_data_engine.student.checkpoint import CheckpointError
    from train.datasets import DatasetError
    from train.evaluate import ModelSpecError

    return (BackendConfigError, BackendError, MapFormatError, CheckpointError, DatasetError, ModelSpecError,
            FileNotFoundError, ValueError)


def eval_cmd(
    models: List[str] = typer.Argument(..., help=_MODEL_HELP),
    dataset: str = typer.Option(..., "--dataset", "-d", help="Benchmark as KIND:DIR; KIND: middlebury-F, middlebury-H, middlebury-Q (or middlebury with --resolution), eth3d, kitti2012, kitti2015, sceneflow (sceneflow-final: the final pass), folder (left/, right/, disparity/ PFM)."),
    resolution: Optional[str] = typer.Option(None, "--resolution", help="Middlebury resolution for middlebury:DIR: F (full), H (half) or Q (quarter); full-resolution scenes are downscaled when the folder of that resolution is absent."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Folder for per_image.parquet (one row per image per model), summary.json and panels/."),
    worst: int = typer.Option(0, "--worst", help="Write panels (left | ground truth | prediction | error) of the N worst images per model to OUT/panels/ (needs --out)."),
    rank_by: str = typer.Option("epe_px", "--rank-by", help="Per-image metric that orders the worst images: epe_px, bp0_5_pct, bp1_pct, bp2_pct, bp3_pct, bp4_pct, d1_pct."),
    region: Optional[str] = typer.Option(None, "--region", help="Region of the table and of --rank-by: nonocc (non-occluded pixels) or all (every pixel with ground truth). Default: the protocol of the method's tables, non-occluded pixels for every benchmark (Middlebury mask0nocc = 255, ETH3D, KITTI disp_noc); all where a set has no masks."),
    average: Optional[str] = typer.Option(None, "--average", help="Averaging over images in the table: pixel (pixel-weighted) or image (each image's rate averaged). Default: the protocol's (Middlebury BP-2 and ETH3D BP-1: image; KITTI D1: pixel). The JSON has both."),
    device: str = typer.Option("auto", "--device", help=_DEVICE_HELP),
    iters: Optional[int] = typer.Option(None, "--iters", help="Refinement iterations of student checkpoints (default: the checkpoint's config); ONNX exports have theirs fixed."),
    amp: bool = typer.Option(False, "--amp/--no-amp", help="Autocast (bf16/fp16) for student checkpoints on CUDA; off: float32 numbers."),
    max_disparity: Optional[float] = typer.Option(None, "--max-disparity", help="SGBM search range in px where the benchmark gives none (Middlebury's calib.txt ndisp is used when present) (default: 256)."),
    limit: Optional[int] = typer.Option(None, "--limit", help="Evaluate only the first N pairs (sorted by name)."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary (all regions, both averagings, definitions) as JSON on stdout instead of the table."),
    allow_seen: bool = typer.Option(False, "--allow-seen", help="Score a student checkpoint even on pairs its training_data.json says it was trained on (benchmark pairs imported into its training shards); refused otherwise. The summary's seen_in_training counts them."),
) -> None:
    """Zero-shot evaluation of one or several models on a stereo benchmark:
    EPE (px), BP-0.5/1/2/3/4 (%), D1 (%) on non-occluded and on all pixels,
    pixel-weighted and image-averaged. The table follows the benchmark's published
    protocol by default and names it. Exits 1 when a model failed on some pairs."""
    from train.evaluate import evaluate, summary_table

    if average is not None and average not in ("pixel", "image"):
        fail(f"--average must be pixel or image, got {average!r}")

    progress = Progress(TextColumn("[bold]eval"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[name]}"),
                        TimeElapsedColumn(), console=console, transient=True, disable=not console.is_terminal)
    task = progress.add_task("eval", total=None, name="")

    def on_image(done: int, total: int, name: str) -> None:
        progress.update(task, completed=done, total=total, name=name)

    try:
        with progress:
            result = evaluate(
                models, dataset, resolution=resolution, device=device, iters=iters, amp=amp,
                max_disparity=max_disparity, limit=limit, out_dir=out, worst=worst, rank_by=rank_by,
                region=region, progress=on_image, allow_seen=allow_seen,
            )
    except _user_errors() as exc:
        fail(str(exc))
    if as_json:
        sys.stdout.write(json.dumps(result.to_json(), indent=1) + "\n")
    else:
        out_console.print(summary_table(result, region=region, average=average))
        if out is not None:
            console.print(f"wrote {out / 'per_image.parquet'} and {out / 'summary.json'}"
                          + (f" and panels in {out / 'panels'}" if worst else ""))
    failed = {label: s["n_failed"] for label, s in result.summary.items() if s["n_failed"]}
    for label, n in failed.items():
        first = next(r["error"] for r in result.rows if r["model"] == label and r["error"])
        console.print(f"[yellow]{label}: failed on {n} pair(s)[/], e.g. {first}", highlight=False)
    raise typer.Exit(1 if failed else 0)


def export_cmd(
    ckpt: Path = typer.Argument(..., help="Student checkpoint folder (config.json + model.safetensors)."),
    onnx: Path = typer.Option(..., "--onnx", help="ONNX file to write. Inputs left/right float32 [B,3,H,W] RGB 0-255, output disp [B,1,H,W]; batch, height, width dynamic (padded to multiples of 32 inside; the padded width must be >= the model's max_disparity). Works as --teacher onnx:FILE."),
    iters: int = typer.Option(8, "--iters", help="Refinement iterations baked into the graph."),
    opset: int = typer.Option(17, "--opset", help="ONNX opset (17 to 20)."),
    check: bool = typer.Option(True, "--check/--no-check", help="Compare onnxruntime with PyTorch on random, synthetic textured and (with --check-dataset) real pairs."),
    check_dataset: Optional[str] = typer.Option(None, "--check-dataset", help="Benchmark SPEC KIND:DIR whose first pairs join the parity check (real images)."),
    check_limit: int = typer.Option(2, "--check-limit", help="Pairs of --check-dataset to check."),
    tolerance: float = typer.Option(1e-2, "--tolerance", help="Largest acceptable max absolute disparity difference (px); above it the command exits 1 (the file is kept)."),
    as_json: bool = typer.Option(False, "--json", help="Print the export report as JSON on stdout."),
) -> None:
    """Export a student checkpoint to ONNX and check parity with PyTorch
    (max and mean absolute disparity difference, px)."""
    from rich.table import Table

    from train.export import ExportError, ParityError, export_onnx

    code = 0
    try:
        report = export_onnx(ckpt, onnx, iters=iters, opset=opset, check=check, tolerance_px=tolerance,
                             check_dataset=check_dataset, check_limit=check_limit)
    except ParityError as exc:
        report, code = exc.report, 1
        console.print(f"[red]parity check failed:[/] {exc}", highlight=False)
    except ExportError as exc:
        fail(str(exc), 1)
    except _user_errors() as exc:
        fail(str(exc))
    if as_json:
        sys.stdout.write(json.dumps(report.to_json(), indent=1) + "\n")
    else:
        console.print(f"wrote {report.onnx_path} ({report.file_bytes / 2**20:.1f} MiB, opset {report.opset}, "
                      f"{report.iters} iterations, {report.export_seconds:.1f} s)")
        if report.parity:
            t = Table(title=f"ONNX vs PyTorch (tolerance {report.tolerance_px:g} px)")
            for col in ("input", "shape", "max |diff| px", "mean |diff| px"):
                t.add_column(col, justify="left" if col in ("input", "shape") else "right")
            for c in report.parity:
                t.add_row(c.name, "x".join(map(str, c.shape)), f"{c.max_abs_diff_px:.3g}", f"{c.mean_abs_diff_px:.3g}")
            out_console.print(t)
    raise typer.Exit(code)


def bench_cmd(
    models: List[str] = typer.Argument(..., help=_MODEL_HELP),
    height: int = typer.Option(480, "--height", help="Input height in px (>= 32)."),
    width: int = typer.Option(640, "--width", help="Input width in px (>= 32; an ONNX export needs at least its max_disparity)."),
    device: str = typer.Option("auto", "--device", help=_DEVICE_HELP),
    iters: Optional[int] = typer.Option(None, "--iters", help="Refinement iterations of student checkpoints (default: the checkpoint's config)."),
    amp: bool = typer.Option(True, "--amp/--no-amp", help="Autocast (fp16/bf16) for student checkpoints on CUDA, the deployed precision (ignored on the CPU, whose timings are labelled CPU)."),
    batch: int = typer.Option(1, "--batch", help="Pairs per call (batched for torch/onnx models, a loop for SGBM)."),
    warmup: int = typer.Option(3, "--warmup", help="Untimed calls per model before timing."),
    repeats: int = typer.Option(10, "--repeats", help="Timed calls per model, interleaved across models."),
    max_disparity: Optional[float] = typer.Option(None, "--max-disparity", help="SGBM search range in px (default: 256, capped by the width)."),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="Also write the JSON report to this file."),
    as_json: bool = typer.Option(False, "--json", help="Print the JSON report on stdout instead of the table."),
) -> None:
    """Latency (median, p90), throughput and peak memory of several models at
    one resolution, measured in one interleaved run so that ratios hold on a
    noisy machine."""
    from train.bench import bench

    try:
        report = bench(models, height=height, width=width, device=device, iters=iters, amp=amp, batch=batch,
                       warmup=warmup, repeats=repeats, max_disparity=max_disparity)
    except _user_errors() as exc:
        fail(str(exc))
    text = json.dumps(report.to_json(), indent=1)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")
    if as_json:
        sys.stdout.write(text + "\n")
    else:
        out_console.print(report.table())


__all__ = ["bench_cmd", "eval_cmd", "export_cmd"]
