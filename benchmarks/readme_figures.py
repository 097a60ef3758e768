"""Regenerate the README's measured numbers: rewrites the blocks between ``<!-- figures:NAME -->`` and ``<!-- /figures:NAME -->``.

Blocks:

- ``demo``: the label-accuracy table and kept/rejected counts of the default
  demo (``sde demo``: 48 frames, 640x360), from the run's ``demo_report.json``;
- ``summary``: the end-of-run summary ``sde curate`` prints for that same
  demo output (re-run on it: nothing is redone, the summary is the real one);
- ``report``: ``benchmarks/bench_report.py`` (time and peak memory of
  ``sde report`` over 10,000 sidecars of 100 rows and 1,000 of 1,000 rows).

Usage: python benchmarks/readme_figures.py [--only demo,summary,report] [--report-json FILE,FILE]

``--report-json`` uses bench_report outputs already measured instead of
re-running them (minutes on 2 cores). Prints which blocks changed; exits 1 if
a marker pair is missing.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
sys.path.insert(0, str(ROOT))
from scratch import scratch_dir  # noqa: E402 - benchmarks/ is the script's folder

LABEL_ROWS = (("all_teacher_valid", "all teacher-valid"), ("lr_consistent", "left-right consistent"),
              ("normal_consistent", "normal-consistent"))
REASON_WORDS = {"duplicate": "duplicate (a paused camera)", "low_consistency": "low consistency"}


def demo_block(work: Path) -> tuple[str, Path]:
    from stereo_data_engine.demo import run_demo

    out = work / "demo"
    report = run_demo(out)
    if not report["ok"]:
        raise SystemExit(f"the demo failed: {json.dumps(report)[:2000]}")
    labels = report["label_accuracy_vs_ground_truth"]
    lines = ["| pixels supervised | EPE px | bad-1 % | bad-3 % |", "|---|---|---|---|"]
    for key, name in LABEL_ROWS:
        e = labels[key]
        cells = [f"{e['epe_px']:.2f}", f"{e['bad1_pct']:.1f}", f"{e['bad3_pct']:.2f}" if e["bad3_pct"] < 1 else f"{e['bad3_pct']:.1f}"]
        if key == "normal_consistent":
            cells = [f"**{c}**" for c in cells]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    rejected = ", ".join(f"{n} {REASON_WORDS.get(code, code.replace('_', ' '))}"
                         for code, n in report["rejected_by_reason"].items())
    sky = f" (sky mask IoU against the truth: {report['sky_iou']:.2f}.)" if report.get("sky_iou") is not None else ""
    lines += ["", f"{report['frames_kept']} of {report['frames_total']} frames kept; rejected: {rejected or 'none'}.{sky}"]
    return "\n".join(lines), out


def summary_block(demo_out: Path) -> str:
    """What ``sde curate`` prints at the end for the demo's output (a resume: the same options as the demo)."""
    scene = json.loads((demo_out / "input" / "scene.json").read_text())
    clip = next(p for p in (demo_out / "input").iterdir() if p.stem == "clip" and p.suffix in (".mp4", ".avi"))
    cmd = [sys.executable, "-m", "cli.main", "curate", str(clip), "--out", str(demo_out / "shards"), "--stride", "1",
           "--fov-deg", repr(float(scene["rig"]["fov_deg"])), "--rig", "parallel", "--mono",
           f"files:{demo_out / 'input' / 'mono'}", "--mono-output", "inverse", "--samples-per-shard", "16"]
    env = dict(os.environ, COLUMNS="400", TERM="dumb")  # one line per line: no wrapping by rich
    env.pop("FORCE_COLOR", None)
    res = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    text = res.stderr
    if "already done (resuming)" not in text:
        raise SystemExit(f"re-running the demo's curation did not resume (options drifted from the demo?):\n{text}")
    start = text.index("done: ")
    shown = text[start:].replace(str(demo_out / "shards"), "demo-out/shards")
    return "```text\n$ sde curate demo-out/input/clip.mp4 --out demo-out/shards ...   # the demo's run\n" + shown.rstrip() + "\n```"


REPORT_RUNS = ((10_000, 100), (1_000, 1_000))  # (shards, rows): the 10k sidecars; 1M frames in default-size shards


def report_block(args, work: Path) -> str:
    if args.report_json:
        runs = [json.loads(Path(f).read_text()) for f in args.report_json.split(",")]
    else:
        runs = []
        for shards, rows in REPORT_RUNS:
            res = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_report.py"), "--shards", str(shards),
                                  "--rows", str(rows), "--work", str(work / "bench-report")],
                                 cwd=ROOT, capture_output=True, text=True, timeout=3600)
            if res.returncode:
                raise SystemExit(res.stderr)
            runs.append(json.loads(res.stdout))
    lines = [f"`python benchmarks/bench_report.py [--shards S --rows R]` (generated sidecars with the real schema, "
             f"plus three real shards with their rejected tars; {runs[0]['machine']['cpus']} shared CPU cores; "
             f"median of {len(runs[0]['runs'])} runs; peak RSS includes ~100 MiB of imports):", "",
             "| sidecars × rows | frames | `sde report` | whole command | peak RSS | page |", "|---|---|---|---|---|---|"]
    for r in runs:
        lines.append(f"| {r['shards']:,} × {r['rows_per_shard']:,} | {r['frames']:,} | **{r['report_s_median']:.1f} s** | "
                     f"{r['command_wall_s_median']:.1f} s | **{r['peak_rss_mib_median']:.0f} MiB** | "
                     f"{r['html_mb']:.2f} MB, {r['thumbnails']} thumbnails |")
    lines += ["", "Most of the time is the ~2 ms it takes to open and read each parquet file: the same frames in "
              "shards of the default 1,000 frames report several times faster."]
    return "\n".join(lines)


def rewrite(text: str, name: str, body: str) -> tuple[str, bool]:
    pattern = re.compile(rf"(<!-- figures:{name} -->\n)(.*?)(<!-- /figures:{name} -->)", re.S)
    m = pattern.search(text)
    if m is None:
        raise SystemExit(f"README.md: no <!-- figures:{name} --> ... <!-- /figures:{name} --> block")
    new = text[: m.start()] + m.group(1) + body.rstrip() + "\n" + m.group(3) + text[m.end():]
    return new, new != text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="demo,summary,report", help="comma-separated blocks to regenerate")
    ap.add_argument("--report-json", default=None,
                    help="bench_report.py outputs (comma-separated) to use instead of re-running it")
    ap.add_argument("--work", type=Path, default=None)
    args = ap.parse_args()
    only = [b.strip() for b in args.only.split(",") if b.strip()]
    unknown = set(only) - {"demo", "summary", "report"}
    if unknown:
        raise SystemExit(f"--only: unknown block(s) {sorted(unknown)}")
    work = args.work or scratch_dir("sde-readme-")
    text = README.read_text(encoding="utf-8")
    blocks = {}
    demo_out = None
    if "demo" in only or "summary" in only:
        body, demo_out = demo_block(work)
        if "demo" in only:
            blocks["demo"] = body
    if "summary" in only:
        blocks["summary"] = summary_block(demo_out)
    if "report" in only:
        blocks["report"] = report_block(args, work)
    for name, body in blocks.items():
        text, changed = rewrite(text, name, body)
        print(f"{name}: {'updated' if changed else 'unchanged'}")
    README.write_text(text, encoding="utf-8")


if __name__ == "__main__":
    main()
