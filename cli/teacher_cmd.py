"""``sde teacher``: feature teachers for ``sde train --feature-teacher`` made from other projects' models.

Run once, by hand, outside curation and training. Registered in :mod:`cli.main`
as ``app.add_typer(teacher_app, name="teacher")``. Exit codes: 0 written;
1 the parity check failed (nothing written); 2 unusable options or inputs.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import typer

from cli.console import console, fail

# train.augment.DEFAULT_CROP and train.foundation_teacher's defaults, not imported: the CLI starts without
# torch (tests/test_foundation_teacher.py checks they agree).
DEFAULT_HEIGHT, DEFAULT_WIDTH = 320, 736
DEFAULT_OPSET, DEFAULT_TOLERANCE = 17, 1e-3

teacher_app = typer.Typer(help="Make feature teachers for `sde train --feature-teacher` from other projects' models "
                               "(run once, outside curation and training).", no_args_is_help=True)


@teacher_app.callback()
def _group() -> None:
    """Make feature teachers for `sde train --feature-teacher` from other projects' models."""


@teacher_app.command("export-foundation")
def export_foundation(
    repo: Path = typer.Option(..., "--repo", help="Your checkout of github.com/NVlabs/FoundationStereo: its core.extractor.Feature is imported from there (the folder is put first on sys.path for the export); nothing of it is copied into this project."),
    ckpt: Path = typer.Option(..., "--ckpt", help="FoundationStereo's checkpoint (e.g. pretrained_models/23-51-11/model_best_bp2.pth), with cfg.yaml beside it. Read by torch.load with weights_only=True when it holds only tensors and containers; otherwise UNPICKLED with weights_only=False, which runs code stored in the file: give only a checkpoint you trust (the log says when it happens)."),
    out: Path = typer.Option(..., "--out", "-o", help="ONNX file to write: input left float32 [B,3,H,W] RGB 0-255 (normalised inside), outputs features_4, features_8, features_16, features_32 [B,C,H/s,W/s]; use it as --feature-teacher onnx:FILE."),
    height: int = typer.Option(DEFAULT_HEIGHT, "--height", help="Input height baked into the graph (a multiple of 32): the training crop's, padded to 32. FoundationStereo sizes its ViT input from H, W, so one file serves one size."),
    width: int = typer.Option(DEFAULT_WIDTH, "--width", help="Input width baked into the graph (a multiple of 32): the training crop's, padded to 32."),
    opset: int = typer.Option(DEFAULT_OPSET, "--opset", help="ONNX opset (17 to the exporter's maximum)."),
    cfg: Optional[Path] = typer.Option(None, "--cfg", help="FoundationStereo's model config (default: cfg.yaml beside --ckpt)."),
    tolerance: float = typer.Option(DEFAULT_TOLERANCE, "--tolerance", help="Largest accepted max |ONNX - PyTorch| per stride, relative to the features' max |value|, on a batch of two random images."),
    as_json: bool = typer.Option(False, "--json", help="Print the report as JSON on stdout."),
) -> None:
    """Export FoundationStereo's feature network (the paper's feature teacher) as an ONNX file for
    `sde train distill/recipe --feature-teacher onnx:FILE` (docs/foundation-teacher.md)."""
    from train.foundation_teacher import FoundationExportError, FoundationParityError, export_foundation_features

    try:
        report = export_foundation_features(repo, ckpt, out, height=height, width=width, opset=opset, cfg=cfg,
                                            tolerance=tolerance,
                                            log=lambda m: console.print(m, highlight=False, markup=False))
    except FoundationParityError as exc:
        fail(str(exc), code=1)
    except FoundationExportError as exc:
        fail(str(exc))
    if as_json:
        sys.stdout.write(json.dumps(report.to_json(), indent=2) + "\n")
    else:
        console.print(f"use it with: sde train recipe --feature-teacher onnx:{report.onnx_path}", highlight=False,
                      markup=False)
