"""FoundationStereo's feature network exported as an ``onnx:`` feature teacher (``sde teacher export-foundation``).

The method distils the stereo teacher's own features into the student, and
FoundationStereo is that teacher. This module turns the user's checkout of
its repository and its released checkpoint into one ONNX file that
``--feature-teacher onnx:FILE`` (:class:`train.feature_teacher.OnnxFeatureTeacher`)
reads. Nothing of FoundationStereo is part of this project: its code is
imported from the checkout given (put first on ``sys.path`` for the export,
dropped from ``sys.modules`` after), its weights come from the user's file.

The graph (``docs/foundation-teacher.md``):

- input ``left``: float32 ``[B, 3, H, W]``, RGB in 0–255, the convention of every
  ``onnx:`` model of this project; normalised inside as FoundationStereo
  normalises (x / 255, then ImageNet mean and std);
- outputs ``features_4``, ``features_8``, ``features_16``, ``features_32``:
  float32 ``[B, C_s, H/s, W/s]``, the four levels FoundationStereo's
  ``core.extractor.Feature`` returns (its cost volume is built from the
  first; the others steer its cost filtering);
- B is dynamic; H, W are fixed at export (``--height``, ``--width``: the
  training crop padded to 32). FoundationStereo sizes its ViT input from H, W
  with Python arithmetic, which a trace freezes, so one file serves one size;
  :class:`~train.feature_teacher.OnnxFeatureTeacher` says so if a run feeds
  another.

The checkpoint. FoundationStereo's release is a ``torch.save`` pickle: a dict
whose ``'model'`` is the whole network's state dict (the feature network's
keys start with ``feature.``), with ``cfg.yaml`` beside it. It is read with
``weights_only=True`` first; if it holds more than tensors and plain
containers, it is **unpickled with weights_only=False** — which can run code
stored in the file — and the log says so. This is the one place in the
project that unpickles, and only the file the user names.

After export the file is loaded back through :func:`~train.feature_teacher.load_feature_teacher`
and run next to the PyTorch module on a batch of two (the export traced one:
this checks the batch axis is really dynamic); the relative max difference
per stride must stay within ``tolerance``.

The exported file holds FoundationStereo's weights: its licence (NVIDIA's,
non-commercial research use) applies to it, and the metadata says so.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import os
import pickle
import sys
import time
import warnings
import zipfile
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from torch import nn

from .augment import DEFAULT_CROP
from .feature_teacher import IMAGENET_MEAN, IMAGENET_STD, ONNX_FEATURE_OUTPUTS, load_feature_teacher

FEATURE_MODULE = "core.extractor"  # FoundationStereo's feature network: class Feature(args)
FEATURE_CLASS = "Feature"
STATE_PREFIX = "feature."  # FoundationStereo holds it as `self.feature`
XFORMERS_SWITCH = "XFORMERS_DISABLED"  # read by DINOv2 when imported
CFG_FILE = "cfg.yaml"  # beside the checkpoint, as FoundationStereo's demo reads it
DEFAULT_VIT_SIZE = "vitl"  # what FoundationStereo's demo assumes when cfg.yaml has none
INPUT_NAME = "left"
MIN_OPSET = 17
DEFAULT_OPSET = 17
DEFAULT_TOLERANCE = 1e-3
METADATA_FORMAT = "stereo-data-engine/foundation-features-onnx/1"
UNPICKLE_NOTICE = (
    "{ckpt} holds Python objects beyond tensors and plain containers: unpickling it "
    "(torch.load with weights_only=False), which runs code stored in the file -- use only a checkpoint you trust "
    "(FoundationStereo's own release)"
)
LICENCE_NOTE = ("weights of NVIDIA's FoundationStereo: its licence applies to this file "
                "(non-commercial, research use only)")


class FoundationExportError(RuntimeError):
    """The checkout, the checkpoint or the options cannot give a feature teacher."""


class FoundationParityError(FoundationExportError):
    """The exported graph disagrees with the PyTorch feature network beyond the tolerance."""


@dataclass
class FoundationExportReport:
    """What was written: the file, its inputs and sizes, and the parity figures."""

    onnx_path: str
    repo: str
    checkpoint: str
    height: int
    width: int
    opset: int
    channels: dict[int, int]
    unpickled: bool  # the checkpoint needed weights_only=False
    export_seconds: float
    tolerance: float
    max_rel_diff: dict[int, float] = field(default_factory=dict)  # per stride: max |onnx - torch| / max |torch|

    def to_json(self) -> dict:
        return asdict(self)


class ModelArgs(dict):
    """cfg.yaml's keys the way FoundationStereo's code reads its config: as attributes
    (``args.vit_size``) and as items (``args['max_disp']``, ``args.get(...)``)."""

    def __getattr__(self, name: str):
        try:
            return self[name]
        except KeyError:
            raise AttributeError(f"{CFG_FILE} has no {name!r}") from None


class FoundationFeatures(nn.Module):
    """FoundationStereo's feature network behind this project's ``onnx:`` convention.

    ``left``: float32 ``(B, 3, H, W)`` RGB 0–255, H and W multiples of 32 ->
    ``(features_4, features_8, features_16, features_32)``, each ``(B, C_s, H/s, W/s)``.
    """

    def __init__(self, feature: nn.Module) -> None:
        super().__init__()
        self.feature = feature.eval().requires_grad_(False)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    @torch.no_grad()
    def forward(self, left: torch.Tensor) -> tuple[torch.Tensor, ...]:
        pyramid, _ = self.feature((left / 255 - self.mean) / self.std)  # (levels 1/4 ... 1/32, its ViT map)
        return tuple(pyramid)


def _is_from(module, repo: Path) -> bool:
    places = [getattr(module, "__file__", None) or "", *list(getattr(module, "__path__", None) or [])]
    return any(p and Path(p).resolve().is_relative_to(repo) for p in places)


@contextlib.contextmanager
def checkout_on_path(repo: Path) -> Iterator[None]:
    """``repo`` first on ``sys.path`` while its modules are in use; the modules
    imported from it are dropped from ``sys.modules`` after, so nothing of the
    checkout stays importable (and another checkout can be read in the same process).
    ``XFORMERS_DISABLED`` is set meanwhile, as FoundationStereo's own ONNX export asks."""
    repo = repo.resolve()
    top = FEATURE_MODULE.split(".")[0]
    held = sys.modules.get(top)
    if held is not None and not _is_from(held, repo):
        where = getattr(held, "__file__", None) or list(getattr(held, "__path__", []))
        raise FoundationExportError(f"a module named {top!r} is already imported (from {where}), so {repo}'s "
                                    f"{top}/ cannot be: run the export in a fresh process")
    before = set(sys.modules)
    xformers = os.environ.get(XFORMERS_SWITCH)
    os.environ[XFORMERS_SWITCH] = "1"  # DINOv2's xformers attention does not trace; its plain one does
    sys.path.insert(0, str(repo))
    try:
        yield
    finally:
        sys.path.remove(str(repo))
        if xformers is None:
            os.environ.pop(XFORMERS_SWITCH, None)
        else:
            os.environ[XFORMERS_SWITCH] = xformers
        for name in set(sys.modules) - before:
            if _is_from(sys.modules[name], repo):
                del sys.modules[name]


def read_checkpoint(ckpt: Path, log: Callable[[str], None]) -> tuple[dict[str, torch.Tensor], bool]:
    """FoundationStereo's feature-network weights (``feature.*`` of ``ckpt['model']``,
    prefix stripped) and whether the file had to be unpickled (module doc)."""
    if not zipfile.is_zipfile(ckpt):  # torch.save's format; anything else is not read at all
        raise FoundationExportError(f"checkpoint {ckpt}: not a torch.save file (a zip archive), so not read")
    unpickled = False
    try:
        try:
            payload = torch.load(ckpt, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError:  # the safe reader met a global it does not allow
            log(UNPICKLE_NOTICE.format(ckpt=ckpt))
            unpickled = True
            # The one unpickling load of the project: the user's own FoundationStereo checkpoint (module doc).
            payload = torch.load(ckpt, map_location="cpu", weights_only=False)
    except Exception as exc:  # a truncated or foreign file fails in many ways; say which file and how
        raise FoundationExportError(f"checkpoint {ckpt}: cannot be read by torch.load "
                                    f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from None
    model = payload.get("model") if isinstance(payload, dict) else None
    if not isinstance(model, dict):
        found = sorted(map(str, payload))[:8] if isinstance(payload, dict) else type(payload).__name__
        raise FoundationExportError(f"checkpoint {ckpt}: expected FoundationStereo's training checkpoint, a dict whose "
                                    f"'model' is the network's state dict; found {found}")
    state = {k[len(STATE_PREFIX):]: v for k, v in model.items() if k.startswith(STATE_PREFIX)}
    if not state:
        raise FoundationExportError(f"checkpoint {ckpt}: no '{STATE_PREFIX}*' weights in its 'model' "
                                    f"(FoundationStereo's feature network); keys start {sorted(model)[:4]}")
    return state, unpickled


def read_model_args(cfg_file: Path) -> ModelArgs:
    """cfg.yaml (the config FoundationStereo was trained with) as :class:`ModelArgs`;
    ``vit_size`` defaults as in FoundationStereo's demo."""
    try:
        import yaml
    except ImportError as exc:
        raise FoundationExportError(f"reading {cfg_file} needs PyYAML ({exc}): pip install pyyaml") from None
    try:
        cfg = yaml.safe_load(cfg_file.read_text(encoding="utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise FoundationExportError(f"{cfg_file}: not readable YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(cfg, dict):
        raise FoundationExportError(f"{cfg_file}: expected a mapping of FoundationStereo's options, got "
                                    f"{type(cfg).__name__}")
    cfg.setdefault("vit_size", DEFAULT_VIT_SIZE)
    return ModelArgs(cfg)


def build_foundation_features(repo: Path, state: dict[str, torch.Tensor], args: ModelArgs) -> FoundationFeatures:
    """``core.extractor.Feature(args)`` imported from ``repo`` (within :func:`checkout_on_path`),
    loaded strictly with ``state``."""
    try:
        extractor = importlib.import_module(FEATURE_MODULE)
    except Exception as exc:  # the checkout's own imports (timm, its Utils, ...) fail in their own ways
        raise FoundationExportError(f"cannot import {FEATURE_MODULE} from {repo} ({type(exc).__name__}: {exc}); "
                                    "FoundationStereo's own dependencies must be installed here") from None
    feature_class = getattr(extractor, FEATURE_CLASS, None)
    if not isinstance(feature_class, type) or not issubclass(feature_class, nn.Module):
        raise FoundationExportError(f"{repo}/core/extractor.py has no nn.Module class {FEATURE_CLASS!r} "
                                    "(FoundationStereo's feature network)")
    try:
        feature = feature_class(args)
    except Exception as exc:
        raise FoundationExportError(f"{FEATURE_MODULE}.{FEATURE_CLASS}(cfg) failed ({type(exc).__name__}: "
                                    f"{exc})") from None
    try:
        missing, unexpected = feature.load_state_dict(state, strict=False)
    except RuntimeError as exc:  # a shape mismatch: another vit_size than the checkpoint's
        lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
        raise FoundationExportError(f"the checkpoint's {STATE_PREFIX}* weights do not fit {FEATURE_CLASS}(cfg) "
                                    f"(vit_size={args.get('vit_size')!r}): {lines[min(1, len(lines) - 1)]}") from None
    if missing or unexpected:
        raise FoundationExportError(f"the checkpoint's {STATE_PREFIX}* weights do not fit {FEATURE_CLASS}(cfg): "
                                    f"{len(missing)} missing (e.g. {missing[:2]}), {len(unexpected)} unexpected "
                                    f"(e.g. {unexpected[:2]})")
    return FoundationFeatures(feature).eval()


def _file_sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def export_foundation_features(
    repo: str | os.PathLike,
    ckpt: str | os.PathLike,
    out: str | os.PathLike,
    *,
    height: int = DEFAULT_CROP[0],
    width: int = DEFAULT_CROP[1],
    opset: int = DEFAULT_OPSET,
    cfg: str | os.PathLike | None = None,
    tolerance: float = DEFAULT_TOLERANCE,
    log: Callable[[str], None] = print,
) -> FoundationExportReport:
    """Write FoundationStereo's feature network (checkout ``repo``, checkpoint ``ckpt``,
    its ``cfg`` or the ``cfg.yaml`` beside it) to ``out`` (.onnx) for ``height`` x ``width``
    inputs, check it against PyTorch and return the report (module doc).

    Raises :class:`FoundationExportError` for unusable inputs (each names what was
    expected) and :class:`FoundationParityError` (nothing written) when the graph disagrees.
    """
    from torch.onnx import _constants

    repo, ckpt, out = Path(repo).expanduser(), Path(ckpt).expanduser(), Path(out).expanduser()
    cfg_file = Path(cfg).expanduser() if cfg is not None else ckpt.parent / CFG_FILE
    max_opset = getattr(_constants, "ONNX_TORCHSCRIPT_EXPORTER_MAX_OPSET", _constants.ONNX_MAX_OPSET)
    if out.suffix.lower() != ".onnx":
        raise FoundationExportError(f"{out}: the output file must end in .onnx")
    for name, size in (("height", height), ("width", width)):
        if isinstance(size, bool) or not isinstance(size, int) or size < 32 or size % 32:
            raise FoundationExportError(f"--{name} must be a positive multiple of 32 (the pyramid reaches 1/32; "
                                        f"the training crop padded to 32), got {size!r}")
    if isinstance(opset, bool) or not isinstance(opset, int) or not MIN_OPSET <= opset <= max_opset:
        raise FoundationExportError(f"--opset must be an int in [{MIN_OPSET}, {max_opset}], got {opset!r}")
    if not tolerance >= 0:
        raise FoundationExportError(f"the tolerance must be >= 0, got {tolerance!r}")
    if not repo.is_dir():
        raise FoundationExportError(f"FoundationStereo checkout {repo}: no such folder (a clone of "
                                    "github.com/NVlabs/FoundationStereo)")
    if not (repo / "core" / "extractor.py").is_file():
        raise FoundationExportError(f"{repo} is not a FoundationStereo checkout: expected {repo}/core/extractor.py "
                                    f"(its feature network, class {FEATURE_CLASS})")
    if not ckpt.is_file():
        raise FoundationExportError(f"checkpoint {ckpt}: no such file (FoundationStereo's released .pth, with "
                                    f"{CFG_FILE} beside it)")
    if not cfg_file.is_file():
        raise FoundationExportError(f"{cfg_file}: no such file (FoundationStereo keeps the model's config as "
                                    f"{CFG_FILE} beside the checkpoint; or give --cfg FILE)")
    try:
        import onnx
    except ImportError as exc:
        raise FoundationExportError(f"the export needs onnx and onnxruntime ({exc}): pip install '.[models]'") from None

    args = read_model_args(cfg_file)
    state, unpickled = read_checkpoint(ckpt, log)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    names = list(ONNX_FEATURE_OUTPUTS.values())
    with checkout_on_path(repo):
        model = build_foundation_features(repo, state, args)
        log(f"{FEATURE_MODULE}.{FEATURE_CLASS} from {repo} (vit_size {args.vit_size}), {len(state)} tensors "
            f"from {ckpt}; tracing at {height}x{width}")
        example = torch.rand(1, 3, height, width, generator=torch.Generator().manual_seed(0)) * 255
        start = time.perf_counter()
        with warnings.catch_warnings():
            # FoundationStereo's Python size arithmetic is frozen by the trace (the static H, W, by design);
            # the TorchScript exporter also warns about its own deprecation.
            warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
            warnings.filterwarnings("ignore", category=DeprecationWarning)
            # InstanceNorm has no running statistics: it normalises by the input's in eval mode too.
            warnings.filterwarnings("ignore", message=".*'instance_norm' is set to train=True")
            try:
                torch.onnx.export(model, (example,), str(tmp), input_names=[INPUT_NAME], output_names=names,
                                  dynamic_axes={n: {0: "batch"} for n in [INPUT_NAME, *names]},
                                  opset_version=opset, do_constant_folding=True, dynamo=False)
            except Exception as exc:  # the exporter raises many types; say which op failed
                tmp.unlink(missing_ok=True)
                raise FoundationExportError(f"torch.onnx.export failed: {type(exc).__name__}: {exc}") from None
        seconds = time.perf_counter() - start
        proto = onnx.load(str(tmp))
        onnx.checker.check_model(proto)
        meta = {
            "sde.format": METADATA_FORMAT,
            "sde.inputs": f"left: float32 [B, 3, {height}, {width}] RGB 0-255 (normalised inside: /255, ImageNet "
                          "mean and std)",
            "sde.outputs": ", ".join(f"{n}: float32 [B, C, {height // s}, {width // s}]"
                                     for s, n in ONNX_FEATURE_OUTPUTS.items()),
            "sde.source": f"FoundationStereo {FEATURE_MODULE}.{FEATURE_CLASS}, vit_size {args.vit_size}",
            "sde.checkpoint_sha256": _file_sha256(ckpt),
            "sde.licence": LICENCE_NOTE,
            "sde.torch": torch.__version__,
        }
        for key, value in meta.items():
            entry = proto.metadata_props.add()
            entry.key, entry.value = key, value
        onnx.save(proto, str(tmp))

        report = FoundationExportReport(
            onnx_path=str(out), repo=str(repo), checkpoint=str(ckpt), height=height, width=width, opset=opset,
            channels={}, unpickled=unpickled, export_seconds=round(seconds, 3), tolerance=float(tolerance))
        try:
            report.max_rel_diff, report.channels = _parity(model, tmp, height, width)
        except Exception as exc:  # the loader's checks, or onnxruntime's own error types
            tmp.unlink(missing_ok=True)
            raise FoundationExportError(f"the exported graph does not run as a feature teacher "
                                        f"({type(exc).__name__}: {exc})") from None
    worst = max(report.max_rel_diff.values())
    if not worst <= tolerance:
        tmp.unlink(missing_ok=True)
        raise FoundationParityError(f"ONNX and PyTorch features differ by up to {worst:.3g} of their range "
                                    f"(tolerance {tolerance:g}; per stride {report.max_rel_diff}); nothing written")
    os.replace(tmp, out)
    log(f"wrote {out}: features_4 ... features_32 with {report.channels} channels for {height}x{width} inputs; "
        f"parity max relative difference {worst:.2g}")
    return report


def _parity(model: FoundationFeatures, path: Path, height: int, width: int) -> tuple[dict[int, float], dict[int, int]]:
    """The file loaded as training loads it, on a batch of 2 (one eye each), against PyTorch:
    per stride max |onnx - torch| / max |torch|, and the channel counts."""
    teacher = load_feature_teacher(f"onnx:{path}", "cpu")
    if teacher.strides != tuple(ONNX_FEATURE_OUTPUTS):
        raise ValueError(f"strides {teacher.strides}, expected {tuple(ONNX_FEATURE_OUTPUTS)}")
    images = torch.rand(2, 3, height, width, generator=torch.Generator().manual_seed(1)) * 255
    onnx_feats = teacher(images)
    torch_feats = dict(zip(ONNX_FEATURE_OUTPUTS, model(images)))
    diffs = {s: float((onnx_feats[s] - torch_feats[s]).abs().max() / torch_feats[s].abs().max().clamp_min(1e-12))
             for s in ONNX_FEATURE_OUTPUTS}
    return diffs, dict(teacher.channels)
