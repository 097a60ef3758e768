"""``sde``: the command line, thin over the library.

Options map onto config dataclasses and library calls; all logic lives in
``stereo_data_engine`` and ``train``."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import List, Optional

import typer
from rich.markup import escape
from rich.table import Table

from stereo_data_engine.gates import gate_hint, refilterable_options

from cli.console import console, out_console
from cli.options import config_options
from cli.console import fail as _fail
from cli.progress import FrameProgress, consistency_check, format_bytes, print_reasons, top_reasons

app = typer.Typer(
    name="sde",
    help="The stereo data engine: curate stereo video into pseudo-labelled WebDataset shards.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.command()
@config_options()
def curate(
    sources: List[str] = typer.Argument(..., help="Video files, image-pair folders (with left/ and right/), or manifests (.csv, .txt, .parquet)."),
    out: str = typer.Option(..., "--out", "-o", help="Output folder for shards, sidecars and index.json: a local path or an fsspec URL (s3://bucket/prefix, gs://..., file://...)."),
    threads_per_worker: Optional[int] = typer.Option(None, "--threads-per-worker", help="OpenCV/torch threads per worker (default: the CPUs this process may use / workers)."),
    pin_workers: bool = typer.Option(True, "--pin-workers/--no-pin-workers", help="Run each local worker on its own --threads-per-worker CPUs where they fit (a frame's stages then share one core's caches); --no-pin-workers leaves placement to the kernel (several runs sharing one machine)."),
    as_json: bool = typer.Option(False, "--json", help="Print the run summary as JSON on stdout."),
    progress_every: float = typer.Option(2.0, "--progress-every", help="Seconds between plain progress lines when stderr is not a terminal (a cluster job's log; raise it for quieter logs); a terminal gets a live bar."),
    **options,
) -> None:
    """Curate stereo sources into pseudo-labelled WebDataset shards in OUT.

    Re-running the same command resumes: finished shards are skipped. Exits 0
    only when every source could be read and no frame is an error row, 1
    otherwise (after finishing the rest; the summary names the error
    reasons), 2 for unusable options."""
    from stereo_data_engine.label.backends import BackendConfigError
    from stereo_data_engine.config import CurateConfig
    from stereo_data_engine.run.executor import run_curation
    from stereo_data_engine.ingest.plan import PlanMismatchError
    from stereo_data_engine.run.run_state import CurationError, OutputRefusedError
    from stereo_data_engine.ingest.sources import SourceError, resolve_sources

    try:
        cfg = CurateConfig(**options)
        specs = list(resolve_sources(sources, layout=cfg.layout, right=cfg.right, swap_eyes=cfg.swap_eyes,
                                     calib=cfg.calib))
    except (ValueError, SourceError) as exc:
        _fail(str(exc))

    if not progress_every > 0:
        _fail(f"--progress-every must be > 0 seconds, got {progress_every}")
    if threads_per_worker is not None and threads_per_worker < 1:
        _fail(f"--threads-per-worker must be >= 1, got {threads_per_worker}")
    progress = FrameProgress(console, every_s=progress_every)

    def on_plan(plan, todo):
        skipped = len(plan.shards) - todo
        console.print(f"plan: {len(plan.sources)} source(s), {len(plan.shards)} shard(s)"
                      + (f", {skipped} already done (resuming)" if skipped else ""))
        progress.on_plan(plan, todo)

    def on_shard_done(stats):
        progress.on_shard_done(stats)
        for err in stats.get("source_errors", []):
            console.print(f"[yellow]source error:[/] {escape(str(err['reason']))}", highlight=False)

    try:
        with progress:
            summary = run_curation(specs, cfg, out, threads_per_worker=threads_per_worker, pin_workers=pin_workers,
                                   on_plan=on_plan, on_shard_done=on_shard_done, on_frame=progress.on_frame,
                                   on_start=progress.on_start)
    except (BackendConfigError, PlanMismatchError, SourceError, OutputRefusedError) as exc:
        _fail(str(exc))
    except CurationError as exc:  # e.g. the output is full: finished shards are kept, re-run to go on
        _fail(str(exc), 1)
    except KeyboardInterrupt:
        _fail("interrupted: the finished shards are kept; re-running the same command resumes from them", 130)
    result = {
        "out": str(summary.out_dir), "shards_total": summary.shards_total, "shards_run": summary.shards_run,
        "shards_skipped": summary.shards_skipped, "frames_total": summary.frames_total,
        "frames_kept": summary.frames_kept, "frames_rejected": summary.frames_rejected,
        "frames_error": summary.frames_error, "errors_by_reason": summary.errors_by_reason,
        "rejected_by_reason": summary.rejected_by_reason, "failed_shards": list(summary.failed_shards),
        "retries": summary.retries, "source_errors": summary.source_errors, "exit_code": summary.exit_code,
        "top_rejection_reasons": top_reasons(summary.rejected_by_reason, summary.examples_by_reason.get("rejected", {})),
        "top_error_reasons": top_reasons(summary.errors_by_reason, summary.examples_by_reason.get("error", {})),
        "output_bytes": summary.output_bytes, "rejected_bytes": summary.rejected_bytes,
    }
    result["consistency_check"], result["consistency_note"] = consistency_check(cfg.mono)
    if as_json:
        out_console.print_json(json.dumps(result))
    else:
        console.print(f"done: {summary.frames_kept} of {summary.frames_total} frames kept, {summary.frames_rejected} "
                      f"rejected, {summary.frames_error} error(s) in {summary.shards_total} shard(s), "
                      f"{format_bytes(summary.output_bytes)} of shards"
                      + (f" ({format_bytes(summary.rejected_bytes)} of it rejected samples)" if summary.rejected_bytes else "")
                      + f" → {escape(str(summary.out_dir))}", highlight=False)
        if result["consistency_note"]:
            console.print(f"[yellow]{escape(result['consistency_note'])}[/]", highlight=False)
        print_reasons(console, "rejected by reason", "yellow", summary.rejected_by_reason,
                      summary.examples_by_reason.get("rejected", {}))
        print_reasons(console, "errors by reason", "red", summary.errors_by_reason,
                      summary.examples_by_reason.get("error", {}))
        for code in summary.rejected_by_reason:  # a gate's advice (e.g. eyes_swapped: pass --swap-eyes)
            if gate_hint(code):
                console.print(f"[yellow]{code}[/]: {escape(gate_hint(code))}", highlight=False)
        if summary.failed_shards:
            console.print(f"[red]{len(summary.failed_shards)} shard(s) failed every attempt[/]; re-run the same "
                          "command to retry them", highlight=False)
        if summary.source_errors:
            console.print(f"[red]{len(summary.source_errors)} source(s) could not be fully read[/]", highlight=False)
        if summary.exit_code:
            console.print(f"see `sde stats {escape(str(out))}` for every frame's reason", highlight=False)
    raise typer.Exit(summary.exit_code)


def _out_arg(text: str) -> Path | str:
    """An OUT argument as the library takes it: an fsspec URL stays a URL, a
    local path or ``file://`` URL becomes a :class:`~pathlib.Path` (typer's
    ``Path`` would turn ``file:///abs`` into ``file:/abs``)."""
    from stereo_data_engine.output.storage import is_url, local_path

    return text if is_url(text) else local_path(text)


def _print_stats(s: dict) -> None:
    """The tables of `sde stats`, laid out to fit 80 columns: short metric
    names with the unit in them (stats.LABELS), compact numbers, no side
    borders; long source paths fold instead of being cut."""
    from rich import box

    from stereo_data_engine.inspect.stats import format_number, label

    def table(title: str, **kw) -> Table:
        return Table(title=title, box=box.SIMPLE_HEAD, pad_edge=False, title_justify="left", **kw)

    t = table("frames", show_header=False)
    t.add_column(no_wrap=True)
    t.add_column(justify="right")
    for k in ("frames_total", "frames_kept", "frames_rejected", "frames_error", "shards"):
        t.add_row(k.replace("_", " "), str(s[k]))
    if s["keep_rate"] is not None:
        t.add_row("keep rate", f"{s['keep_rate']:.1%}")
    t.add_row("consistency check", s["consistency_check"])
    out_console.print(t)
    if s["consistency_note"]:
        out_console.print(f"[yellow]{escape(s['consistency_note'])}[/]", highlight=False)
    for title, key in (("rejected by reason", "rejected_by_reason"), ("errors by reason", "errors_by_reason")):
        if s[key]:
            t = table(title)
            t.add_column("reason", overflow="fold")
            t.add_column("frames", justify="right", no_wrap=True)
            for r, n in s[key].items():
                t.add_row(escape(str(r)), str(n))
            out_console.print(t)
    t = table("distributions (frames that reached the masks)",
              caption="fractions: of non-sky pixels (sky: of all pixels)", caption_justify="left")
    t.add_column("metric", no_wrap=True)
    for col in ("n", "mean", "p05", "p25", "p50", "p75", "p95"):
        t.add_column(col, justify="right", no_wrap=True)
    for name, d in s["distributions"].items():
        t.add_row(label(name), str(d["count"]), *(format_number(d[k]) for k in ("mean", "p05", "p25", "p50", "p75", "p95")))
    out_console.print(t)
    t = table("per source")
    t.add_column("source", overflow="fold", ratio=1)
    for col in ("frames", "kept", "rejected", "error"):
        t.add_column(col, justify="right", no_wrap=True)
    for src, d in s["sources"].items():
        t.add_row(escape(str(src)), str(d["frames"]), str(d["kept"]), str(d["rejected"]), str(d["error"]))
    out_console.print(t)


@app.command()
def stats(
    out: str = typer.Argument(..., help="A curation output folder (a path, file:// or fsspec URL)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object instead of tables."),
) -> None:
    """Summarise a curation output: frames seen, kept, rejected by reason,
    distributions of the consistency statistics, per source."""
    from stereo_data_engine.inspect.stats import summarize

    try:
        s = summarize(_out_arg(out))
    except FileNotFoundError as exc:
        _fail(str(exc))
    except (ValueError, OSError) as exc:  # a damaged sidecar: bad data
        _fail(str(exc), 1)
    if as_json:
        sys.stdout.write(json.dumps(s, indent=1) + "\n")
    else:
        _print_stats(s)


@app.command()
def validate(
    out: str = typer.Argument(..., help="A curation output folder (a path, file:// or fsspec URL)."),
    decode_images: bool = typer.Option(True, "--decode/--no-decode", help="Decode every image member (slower, thorough)."),
    as_json: bool = typer.Option(False, "--json", help="Print the report as JSON."),
) -> None:
    """Check every shard and sidecar against schemas/ and the index; exit 1 if any is bad."""
    from stereo_data_engine.inspect.validate import validate_output

    report = validate_output(_out_arg(out), decode_images=decode_images)
    if as_json:
        sys.stdout.write(json.dumps(report, indent=1) + "\n")
    else:
        for problem in report["problems"]:
            out_console.print(f"[red]BAD[/] {escape(problem)}", highlight=False, soft_wrap=True)  # a line each
        colour = "green" if report["ok"] else "red"
        out_console.print(f"[{colour}]{report['shards_checked']} shard(s), {report['samples_checked']} sample(s) checked, "
                          f"{len(report['problems'])} problem(s)[/]")
    raise typer.Exit(0 if report["ok"] else 1)


@app.command("inspect")
def inspect_sample(
    out: str = typer.Argument(..., help="A curation output folder (a path, file:// or fsspec URL)."),
    key: Optional[str] = typer.Argument(None, help="Frame key, e.g. clip_000120 (kept, rejected or error)."),
    output: Path = typer.Option(..., "-o", "--output", help="PNG to write the panel (or contact sheet) to."),
    reason: Optional[str] = typer.Option(None, "--reason", help="Draw a contact sheet of the frames with this reason code (e.g. low_consistency, blurred; or kept) instead of one frame."),
    limit: int = typer.Option(16, "--limit", help="At most this many frames on the contact sheet."),
) -> None:
    """Draw one frame: for a stored frame what the check judged (left, right,
    disparity, stored angle map / both local-plane normal maps, the mask);
    for a frame rejected before the models what its gate measured, decoded
    again from its source. With --reason, a contact sheet of matching frames.
    Exit 1 with a one-line message when the frame or its source cannot be read."""
    from stereo_data_engine.inspect.frame_view import FrameViewError, contact_sheet, render_frame
    from stereo_data_engine.inspect.panel import PanelError, write_png
    from stereo_data_engine.inspect.stats import CHECK_OFF
    from stereo_data_engine.output.shards import StoredSampleError, find_frame

    if (key is None) == (reason is None):
        _fail("give a KEY or --reason CODE (not both)")
    out = _out_arg(out)
    try:
        if reason is not None:
            image, matching = contact_sheet(out, reason, limit)
            write_png(image, output)
            console.print(f"wrote {escape(str(output))} ({min(limit, matching)} of {matching} frame(s) with {escape(reason)})",
                          highlight=False)
            return
        notes: list[str] = []
        write_png(render_frame(out, key, notes), output)
        checked = find_frame(out, key).get("normal_check") != "skipped"
    except (FrameViewError, PanelError, StoredSampleError) as exc:
        _fail(str(exc), 1)
    for note in notes:  # e.g. a frame --keep-rejected would have stored
        console.print(f"[yellow]note:[/] {escape(note)}", highlight=False)
    console.print(f"wrote {escape(str(output))}", highlight=False)
    if not checked:  # the picture's caption says it too
        console.print(f"[yellow]{escape(CHECK_OFF)}[/]", highlight=False)


@app.command(context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
@config_options(refilterable_options(), keep_default=False, help_suffix=" [default: SRC's]")
def refilter(
    ctx: typer.Context,
    src: str = typer.Argument(..., help="A finished curation output (ideally curated with --keep-rejected): a path, file:// or fsspec URL."),
    out: str = typer.Option(..., "--out", "-o", help="Output folder for the re-decided run (a path or file:// URL)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Delete this tool's files in OUT and start afresh."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON on stdout."),
    **thresholds,
) -> None:
    """Re-decide every stored frame of SRC under new thresholds, without any
    model, into OUT (shards, rejected tars, parquet, stats, index, plan). OUT's
    tars are byte-identical to a fresh sde curate with those thresholds.
    Options that need the models or the images again exit 2 naming the option."""
    from stereo_data_engine.inspect.refilter import RefilterDataError, RefilterError, not_refilterable_message, refilter_output

    for arg in ctx.args:
        _fail(not_refilterable_message(arg.split("=", 1)[0]) if arg.startswith("-") else f"unexpected argument {arg!r}")
    try:
        summary = refilter_output(_out_arg(src), _out_arg(out), {k: v for k, v in thresholds.items() if v is not None},
                                  overwrite=overwrite)
    except RefilterDataError as exc:  # SRC is damaged: bad data
        _fail(str(exc), 1)
    except RefilterError as exc:
        _fail(str(exc))
    except KeyboardInterrupt:
        _fail("interrupted: the finished shards are kept; re-running the same command resumes from them", 130)
    result = {"src": str(summary.src), "out": str(summary.dst), "shards_total": summary.shards_total,
              "shards_run": summary.shards_run, "frames_total": summary.frames_total,
              "frames_kept": summary.frames_kept, "frames_rejected": summary.frames_rejected,
              "frames_error": summary.frames_error, "kept_before": summary.kept_before,
              "newly_kept": summary.newly_kept, "newly_rejected": summary.newly_rejected,
              "elapsed_s": summary.elapsed_s}
    if as_json:
        out_console.print_json(json.dumps(result))
    else:
        console.print(f"refiltered: {summary.frames_kept} of {summary.frames_total} frames kept (was "
                      f"{summary.kept_before}; {summary.newly_kept} newly kept, {summary.newly_rejected} newly "
                      f"rejected) in {summary.elapsed_s:.1f} s → {escape(str(summary.dst))}", highlight=False)


@app.command()
def report(
    out: str = typer.Argument(..., help="A curation output folder (a path, file:// or fsspec URL)."),
    output: Optional[Path] = typer.Option(None, "-o", "--output", help="HTML file to write [default: OUT/report.html]."),
    seed: int = typer.Option(0, "--seed", help="Seed of the random sample of kept frames shown."),
    as_json: bool = typer.Option(False, "--json", help="Print what was written as JSON on stdout."),
) -> None:
    """Write one self-contained HTML page of a curation: summary cards, reasons,
    distributions with the run's thresholds, keep rate per source, a what-if
    curve of --min-consistent and thumbnail galleries (nothing fetched online)."""
    from stereo_data_engine.inspect.report import ReportError, write_report

    try:
        info = write_report(_out_arg(out), output, seed=seed)
    except ReportError as exc:
        _fail(str(exc), 1)
    if as_json:
        out_console.print_json(json.dumps(info))
    else:
        console.print(f"wrote {escape(info['path'])} ({format_bytes(info['bytes'])}, {info['frames_total']} frames, "
                      f"{info['thumbnails']} thumbnails)", highlight=False)


@app.command()
def demo(
    out: Path = typer.Argument(Path("demo-out"), help="Folder for the synthetic clip and its curation."),
    frames: int = typer.Option(48, help="Frames in the synthetic clip."),
    workers: int = typer.Option(1, "--workers", "-j", help="Worker processes for the curation."),
) -> None:
    """Make a synthetic stereo clip with exact ground truth, curate it with the
    embedded defaults, print the stats and the label accuracy."""
    from stereo_data_engine.demo import run_demo

    report = run_demo(out, num_frames=frames, workers=workers, console=out_console)
    raise typer.Exit(0 if report["ok"] else 1)


# Probing, importing, training, evaluation and deployment commands live in their own modules.
from cli.eval_cmd import bench_cmd, eval_cmd, export_cmd  # noqa: E402
from cli.import_cmd import import_app  # noqa: E402
from cli.probe_cmd import probe_cmd  # noqa: E402
from cli.teacher_cmd import teacher_app  # noqa: E402
from cli.train_cmd import train_app  # noqa: E402

app.command("probe")(probe_cmd)
app.add_typer(import_app, name="import")
app.add_typer(train_app, name="train")
app.add_typer(teacher_app, name="teacher")
app.command("eval")(eval_cmd)
app.command("export")(export_cmd)
app.command("bench")(bench_cmd)

if __name__ == "__main__":
    app()
