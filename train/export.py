"""ONNX export of a student checkpoint, with a parity check against PyTorch (``sde export``).

The exported graph follows FoundationStereo's ONNX convention, so the file
works as ``--teacher onnx:OUT.onnx`` (and as an ``sde eval``/``sde bench``
MODEL) without options:

- inputs ``left`` and ``right``: float32 ``[B, 3, H, W]``, RGB in 0–255 (the
  network normalises inside);
- output ``disp``: float32 ``[B, 1, H, W]``, positive disparity in pixels of
  the left input (``x_left - x_right``);
- batch, height and width are dynamic; the refinement iteration count is
  fixed at export time.

Sizes. The network works on multiples of 32 (its coarsest feature is at
1/32). The graph takes **any** ``H, W``: it pads both images to the next
multiple of 32 by repeating the last row/column (bottom and right only, so
every pixel keeps its x and its disparity) and crops the output back -- the
exact padding :func:`stereo_data_engine.student.model.pad_to_multiple` does in PyTorch, written
with traced shape arithmetic so the amount is computed at run time (the
model's own ``if`` on the padding amount would be frozen by tracing at the
export size). Inputs that already are multiples of 32 pass through unpadded.
One constraint remains: the padded width must be at least the model's
``max_disparity`` (the correlation volume's disparity loop is unrolled at
export; narrower inputs fail in onnxruntime with a Reshape error instead of
returning wrong numbers). It is recorded in the metadata as
``sde.min_padded_width``.

Exporter. The TorchScript-based exporter (``dynamo=False``): it traces the
volume loops and shape arithmetic as they are and needs no ``onnxscript``.
No operator of the model needed a replacement (``gather`` for the volume
lookup, ``unfold`` for convex upsampling and attention all map to opset 17).

Parity. After export the file is run with onnxruntime (CPU) next to the
PyTorch model (CPU, float32, eval mode) on a random-noise batch of 2 at a
size that is *not* a multiple of 32, on a rendered synthetic stereo scene
(:mod:`stereo_data_engine.synthetic`), and optionally on the first pairs of
a benchmark; the report gives the max and mean absolute disparity
difference (px) per input.

TorchScript is not written: ``torch.jit`` is deprecated and its archives
carry pickled data, which this project never loads.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from stereo_data_engine.student.checkpoint import WEIGHTS_FILE, load_student
from stereo_data_engine.student.model import PAD_MULTIPLE, StudentStereo

from .leakage import ONNX_RECORD_KEY, read_record

INPUT_NAMES = ("left", "right")
OUTPUT_NAME = "disp"
MIN_OPSET = 17
DEFAULT_OPSET = 17
DEFAULT_ITERS = 8
DEFAULT_TOLERANCE_PX = 1e-2
METADATA_FORMAT = "stereo-data-engine/student-onnx/1"


class ExportError(RuntimeError):
    """The model could not be exported or the exported file is unusable."""


class ParityError(ExportError):
    """The exported graph disagrees with PyTorch beyond the tolerance; ``report`` has the numbers."""

    def __init__(self, message: str, report: "ExportReport"):
        super().__init__(message)
        self.report = report


class ExportableStereo(nn.Module):
    """``StudentStereo`` as the exported graph: ``(left, right) -> disp``.

    left, right: float32 ``(B, 3, H, W)`` RGB 0–255, any H, W (padded to
    multiples of 32 inside with run-time shape arithmetic, replicate, bottom/right).
    Returns ``(B, 1, H, W)`` disparity (px, >= 0) after ``iters`` refinement steps.
    """

    def __init__(self, model: StudentStereo, iters: int, multiple: int = PAD_MULTIPLE):
        super().__init__()
        self.model = model
        self.iters = iters
        self.multiple = multiple

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        b = left.shape[0]
        h, w = left.shape[-2], left.shape[-1]
        # (m - x % m) % m rather than an ``if``: traced as graph ops, so the
        # amount follows the run-time size (0 for multiples of m).
        ph = (self.multiple - h % self.multiple) % self.multiple
        pw = (self.multiple - w % self.multiple) % self.multiple
        both = F.pad(torch.cat([left, right], 0), (0, pw, 0, ph), mode="replicate")
        disp = self.model(both[:b], both[b:], iters=self.iters).disparity
        return disp[:, :, :h, :w]


@dataclass(frozen=True)
class ParityCase:
    """One parity input: its name, ``[B, 3, H, W]`` shape, and the absolute
    difference between onnxruntime and PyTorch disparities (px)."""

    name: str
    shape: tuple[int, int, int, int]
    max_abs_diff_px: float
    mean_abs_diff_px: float
    torch_disp_range_px: tuple[float, float]


@dataclass
class ExportReport:
    """What :func:`export_onnx` wrote and how it compared with PyTorch.

    ``min_padded_width``: the graph needs ``ceil32(W) >= this`` (px), the
    model's ``max_disparity`` rounded up to 32. ``parity``: one
    :class:`ParityCase` per input; ``passed`` is ``max_abs_diff_px <=
    tolerance_px`` (None without a check).
    """

    onnx_path: str
    checkpoint: str
    iters: int
    opset: int
    inputs: list[str]
    output: str
    min_padded_width: int
    export_seconds: float
    file_bytes: int
    tolerance_px: float
    parity: list[ParityCase] = field(default_factory=list)

    @property
    def max_abs_diff_px(self) -> float | None:
        return max((c.max_abs_diff_px for c in self.parity), default=None)

    @property
    def passed(self) -> bool | None:
        """None when no parity check ran."""
        worst = self.max_abs_diff_px
        return None if worst is None else bool(worst <= self.tolerance_px)

    def to_json(self) -> dict:
        d = asdict(self)
        d["parity"] = [asdict(c) for c in self.parity]
        d["max_abs_diff_px"] = self.max_abs_diff_px
        d["passed"] = self.passed
        return d


def export_onnx(
    ckpt: str | os.PathLike,
    out_path: str | os.PathLike,
    *,
    iters: int = DEFAULT_ITERS,
    opset: int = DEFAULT_OPSET,
    check: bool = True,
    tolerance_px: float = DEFAULT_TOLERANCE_PX,
    check_dataset: str | None = None,
    check_limit: int = 2,
    raise_on_mismatch: bool = True,
) -> ExportReport:
    """Export the student checkpoint ``ckpt`` to ``out_path`` (``.onnx``) and check it.

    Args:
        ckpt: checkpoint folder (``config.json`` + ``model.safetensors``).
        out_path: the ONNX file to write (replaced atomically).
        iters: refinement iterations baked into the graph (>= 0).
        opset: ONNX opset, 17 to the exporter's maximum.
        check: run the parity check (random, synthetic textured, and
            ``check_dataset`` pairs).
        tolerance_px: largest acceptable max absolute difference (px).
        check_dataset: optional dataset SPEC (``KIND:DIR``); its first
            ``check_limit`` pairs are added to the parity inputs.
        raise_on_mismatch: raise :class:`ParityError` (file kept, report
            attached) when the check fails; else return the failing report.
    """
    from torch.onnx import _constants

    max_opset = getattr(_constants, "ONNX_TORCHSCRIPT_EXPORTER_MAX_OPSET", _constants.ONNX_MAX_OPSET)
    if isinstance(iters, bool) or not isinstance(iters, int) or iters < 0:
        raise ValueError(f"iters must be an int >= 0, got {iters!r}")
    if isinstance(opset, bool) or not isinstance(opset, int) or not MIN_OPSET <= opset <= max_opset:
        raise ValueError(f"opset must be an int in [{MIN_OPSET}, {max_opset}], got {opset!r}")
    if not (tolerance_px >= 0 and math.isfinite(tolerance_px)):
        raise ValueError(f"tolerance_px must be >= 0, got {tolerance_px!r}")
    onnx = _require("onnx")
    ort = _require("onnxruntime")

    ckpt = Path(ckpt)
    out_path = Path(out_path)
    if out_path.suffix.lower() != ".onnx":
        raise ValueError(f"{out_path}: the output file must end in .onnx")
    model = load_student(ckpt, map_location="cpu").eval().requires_grad_(False)
    wrapper = ExportableStereo(model, iters).eval()
    min_width = int(math.ceil(model.config.max_disparity / PAD_MULTIPLE)) * PAD_MULTIPLE
    # Trace at a size whose volume loop covers every disparity bin: width >= max_disparity.
    example = _noise_pair(1, 64, max(64, min_width), seed=0)

    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(out_path.name + ".tmp")
    axes = {0: "batch", 2: "height", 3: "width"}
    start = time.perf_counter()
    with _quiet_exporter():
        try:
            torch.onnx.export(
                wrapper,
                example,
                str(tmp),
                input_names=list(INPUT_NAMES),
                output_names=[OUTPUT_NAME],
                dynamic_axes={INPUT_NAMES[0]: axes, INPUT_NAMES[1]: axes, OUTPUT_NAME: axes},
                opset_version=opset,
                do_constant_folding=True,
                dynamo=False,
            )
        except Exception as exc:  # the exporter raises many types; report which op failed
            tmp.unlink(missing_ok=True)
            raise ExportError(f"{ckpt}: torch.onnx.export failed: {type(exc).__name__}: {exc}") from exc
    seconds = time.perf_counter() - start
    wrapper.eval()  # the exporter restores the training flag on exit; keep eval for parity

    proto = onnx.load(str(tmp))
    # The tracer leaves the output's channel axis symbolic (it comes out of a Slice); it is 1.
    channel = proto.graph.output[0].type.tensor_type.shape.dim[1]
    channel.ClearField("dim_param")
    channel.dim_value = 1
    onnx.checker.check_model(proto, full_check=True)
    meta = {
        "sde.format": METADATA_FORMAT,
        "sde.inputs": "left, right: float32 [B, 3, H, W] RGB 0-255",
        "sde.output": "disp: float32 [B, 1, H, W] left disparity in px",
        "sde.iters": str(iters),
        "sde.max_disparity": str(model.config.max_disparity),
        "sde.pad_multiple": str(PAD_MULTIPLE),
        "sde.min_padded_width": str(min_width),
        "sde.checkpoint_sha256": _sha256(ckpt / WEIGHTS_FILE),
        "sde.config": model.config.to_json(indent=None),
        "sde.torch": torch.__version__,
    }
    record = read_record(ckpt)
    if record is not None:  # what the checkpoint was trained on travels with it (train.leakage)
        meta[ONNX_RECORD_KEY] = json.dumps(record, separators=(",", ":"))
    del proto.metadata_props[:]
    for k, v in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.save(proto, str(tmp))
    os.replace(tmp, out_path)

    report = ExportReport(
        onnx_path=str(out_path), checkpoint=str(ckpt), iters=iters, opset=opset, inputs=list(INPUT_NAMES),
        output=OUTPUT_NAME, min_padded_width=min_width, export_seconds=round(seconds, 3),
        file_bytes=out_path.stat().st_size, tolerance_px=float(tolerance_px),
    )
    if check:
        cases = parity_inputs(model.config.max_disparity, check_dataset=check_dataset, check_limit=check_limit)
        report.parity = check_parity(wrapper, out_path, cases, ort=ort)
        if report.passed is False and raise_on_mismatch:
            raise ParityError(
                f"{out_path}: ONNX and PyTorch disagree by up to {report.max_abs_diff_px:.4g} px "
                f"(tolerance {tolerance_px:g} px)", report,
            )
    return report


def parity_inputs(
    max_disparity: int, *, check_dataset: str | None = None, check_limit: int = 2
) -> list[tuple[str, torch.Tensor, torch.Tensor]]:
    """Named ``(left, right)`` float32 ``(B, 3, H, W)`` 0–255 pairs for the parity check:

    - ``random``: uniform noise, batch 2, H = 70, W = ceil32(max_disparity) + 38
      (neither a multiple of 32: exercises the in-graph padding and dynamic batch);
    - ``synthetic``: a rendered textured scene with occlusions, 1 × 96 × max(256, ceil32(max_disparity) + 64);
    - ``<name>``: the first ``check_limit`` pairs of ``check_dataset``.
    """
    from stereo_data_engine.synthetic import default_scene, render_frame

    wide = int(math.ceil(max_disparity / PAD_MULTIPLE)) * PAD_MULTIPLE
    cases = [("random", *_noise_pair(2, 70, wide + 38, seed=1))]
    frame = render_frame(default_scene(max(256, wide + 64), 96, seed=3, subtitle=False), 0.0)
    cases.append(("synthetic", _to_tensor(frame.left), _to_tensor(frame.right)))
    if check_dataset:
        from .datasets import open_dataset

        ds = open_dataset(check_dataset).limit(check_limit)
        for sample in ds:
            if sample.left.shape[1] < wide - PAD_MULTIPLE + 1:
                continue  # narrower than the graph supports
            cases.append((f"{ds.kind}:{sample.name}", _to_tensor(sample.left), _to_tensor(sample.right)))
    return cases


def check_parity(
    wrapper: ExportableStereo, onnx_path: str | os.PathLike, cases, *, ort=None
) -> list[ParityCase]:
    """Run every case through onnxruntime (CPU) and the PyTorch model
    (``wrapper.model(left, right, iters)``, its own padding); the absolute
    disparity difference per case (px)."""
    ort = ort or _require("onnxruntime")
    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    wrapper = wrapper.eval()
    out = []
    for name, left, right in cases:
        with torch.inference_mode():  # the model itself, not the wrapper: its own padding is the reference
            ref = wrapper.model(left, right, iters=wrapper.iters).disparity.numpy()
        got = session.run([OUTPUT_NAME], {INPUT_NAMES[0]: left.numpy(), INPUT_NAMES[1]: right.numpy()})[0]
        if got.shape != ref.shape:
            raise ExportError(f"{onnx_path}: output {got.shape} for input {tuple(left.shape)}, PyTorch gives {ref.shape}")
        diff = np.abs(got.astype(np.float64) - ref.astype(np.float64))
        out.append(
            ParityCase(
                name=name,
                shape=tuple(int(s) for s in left.shape),
                max_abs_diff_px=float(diff.max()),
                mean_abs_diff_px=float(diff.mean()),
                torch_disp_range_px=(float(ref.min()), float(ref.max())),
            )
        )
    return out


# ---------------------------------------------------------------------------
# helpers


def _noise_pair(b: int, h: int, w: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 3, h, w, generator=g) * 255.0, torch.rand(b, 3, h, w, generator=g) * 255.0


def _to_tensor(image: np.ndarray) -> torch.Tensor:
    """uint8 ``(H, W, 3)`` → float32 ``(1, 3, H, W)`` 0–255."""
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float()


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(4 << 20):
            digest.update(chunk)
    return digest.hexdigest()


def _require(module: str):
    try:
        return __import__(module)
    except ImportError as exc:
        raise ExportError(f"ONNX export needs {module} ({exc}); install it with `pip install '.[models]'`") from None


@contextlib.contextmanager
def _quiet_exporter():
    """The TorchScript exporter warns about every Python-level shape check it
    freezes and about its own deprecation; those are expected here (the checks
    are input validation, the frozen sizes are covered by the padding above)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        warnings.filterwarnings("ignore", message=".*[Cc]onstant folding.*")
        yield


def read_export_metadata(onnx_path: str | os.PathLike) -> dict[str, str]:
    """The ``sde.*`` metadata of an exported file ({} for other ONNX files)."""
    onnx = _require("onnx")
    proto = onnx.load(str(onnx_path), load_external_data=False)
    return {p.key: p.value for p in proto.metadata_props if p.key.startswith("sde.")}


__all__ = [
    "DEFAULT_ITERS",
    "DEFAULT_OPSET",
    "INPUT_NAMES",
    "OUTPUT_NAME",
    "ExportError",
    "ExportReport",
    "ExportableStereo",
    "ParityCase",
    "ParityError",
    "check_parity",
    "export_onnx",
    "parity_inputs",
    "read_export_metadata",
]
