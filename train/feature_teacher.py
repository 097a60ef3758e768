"""The feature teacher of distillation: a frozen stereo model (or Depth Anything V2) giving features at the student's strides.

``torch:CKPT`` — a stereo network in the student checkpoint format (config +
weights; e.g. the heavy reference of ``sde train recipe``): its own feature
pyramid is the target, as the method distils the stereo teacher's features.
``onnx:FILE`` — an ONNX stereo teacher (inputs ``left``, ``right``: float32
[B, 3, H, W] RGB 0–255, the curation teacher's convention) with extra outputs
named ``features_4``, ``features_8``, ``features_16``, ``features_32`` (any
non-empty subset; :data:`ONNX_FEATURE_OUTPUTS`): the left image's features,
[B, C_s, H/s, W/s] with a static C_s, at stride s = 4 … 32 (FoundationStereo's
own pyramid is 1/4 … 1/32). A feature network alone (input ``left`` only, the
same convention) is accepted too: ``sde teacher export-foundation`` writes
FoundationStereo's that way (:mod:`train.foundation_teacher`). A graph with a
static H, W (that one) takes exactly that size.
``hf:DIR`` — Depth Anything V2's neck (the fallback when no stereo teacher in a
loadable form is at hand).
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class FeatureTeacher(nn.Module):
    """A frozen Depth Anything V2 (transformers) giving multi-scale features.

    The teacher features are the neck's reassembled maps (the DPT pyramid built
    from four ViT layers, before fusion). The padded student input is resized by
    ``patch / 16`` (518 -> 14 px patches cover 16 student pixels), so the maps
    of reassemble factor ``f`` land at student stride ``16 / f``: factors
    (4, 2, 1, 0.5) give strides 4, 8, 16, 32, exactly the student's pyramid.

    Input (N, 3, H, W) 0–255 RGB with H, W multiples of 32; output
    ``{stride: (N, C_stride, H / stride, W / stride)}``. Always in eval mode, no gradients.
    """

    def __init__(self, model: nn.Module, mean: tuple[float, ...] = IMAGENET_MEAN, std: tuple[float, ...] = IMAGENET_STD):
        super().__init__()
        config = model.config
        patch = config.patch_size
        self.patch = int(patch if isinstance(patch, int) else patch[0])
        strides = [16 / f for f in config.reassemble_factors]
        if any(s not in (4, 8, 16, 32) for s in strides):
            raise ValueError(f"reassemble_factors {config.reassemble_factors} do not map onto strides 4, 8, 16, 32")
        self.strides = tuple(int(s) for s in strides)
        self.channels = dict(zip(self.strides, (int(c) for c in config.neck_hidden_sizes)))
        self.model = model.eval().requires_grad_(False)
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1) * 255, persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1) * 255, persistent=False)

    def train(self, mode: bool = True) -> "FeatureTeacher":
        return super().train(False)  # frozen: BatchNorm/Dropout stay in eval

    @torch.no_grad()
    def forward(self, images: torch.Tensor) -> dict[int, torch.Tensor]:
        h, w = images.shape[-2:]
        if h % 32 or w % 32:
            raise ValueError(f"teacher input must be padded to multiples of 32, got {h}x{w}")
        ph, pw = h // 16, w // 16
        x = F.interpolate(images, size=(ph * self.patch, pw * self.patch), mode="bilinear", align_corners=False,
                          antialias=True)
        maps = self.model.backbone((x - self.mean) / self.std).feature_maps
        feats = self.model.neck.reassemble_stage(list(maps), ph, pw)
        return dict(zip(self.strides, feats))


class StereoFeatureTeacher(nn.Module):
    """A frozen stereo network's own feature pyramid (a student-format checkpoint).

    Input (N, 3, H, W) 0–255 RGB with H, W multiples of 32 (both eyes stacked, as the
    student's features are); output ``{stride: (N, C_stride, H / stride, W / stride)}``
    for strides 4, 8, 16, 32, normalised inside as the network was trained.
    """

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model.eval().requires_grad_(False)
        self.strides = (4, 8, 16, 32)
        self.channels = dict(zip(self.strides, (int(c) for c in model.config.feature_channels)))

    def train(self, mode: bool = True) -> "StereoFeatureTeacher":
        return super().train(False)

    @torch.no_grad()
    def forward(self, images: torch.Tensor) -> dict[int, torch.Tensor]:
        h, w = images.shape[-2:]
        if h % 32 or w % 32:
            raise ValueError(f"teacher input must be padded to multiples of 32, got {h}x{w}")
        feats = self.model.features((images - self.model.mean) / self.model.std)
        return dict(zip(self.strides, feats))


ONNX_FEATURE_OUTPUTS = {4: "features_4", 8: "features_8", 16: "features_16", 32: "features_32"}
# The output types the GPU path can bind to torch tensors: (torch dtype, numpy dtype).
ONNX_OUTPUT_DTYPES = {"tensor(float)": (torch.float32, np.float32), "tensor(float16)": (torch.float16, np.float16)}
CPU_PROVIDER, CUDA_PROVIDER = "CPUExecutionProvider", "CUDAExecutionProvider"


def onnx_feature_providers(device: str, available: Sequence[str]) -> tuple[list, str | None]:
    """onnxruntime providers for a feature teacher on the training ``device``, given
    the ``available`` ones (``ort.get_available_providers()``), and a note when the
    device is not the CPU but the teacher has to run there.

    ``cuda`` / ``cuda:N`` -> the CUDA provider on GPU N (the CPU behind it for any
    operator it lacks) when this onnxruntime has it; anything else -> the CPU. Unlike
    a curation backend's ``--device cuda``, a missing CUDA provider is not an error:
    training still works, with the features copied to the GPU every step."""
    target = torch.device(device)
    if target.type == "cpu":
        return [CPU_PROVIDER], None
    if target.type == "cuda" and CUDA_PROVIDER in available:
        return [(CUDA_PROVIDER, {"device_id": target.index or 0}), CPU_PROVIDER], None
    why = ("this onnxruntime has no CUDAExecutionProvider (install onnxruntime-gpu)" if target.type == "cuda"
           else f"onnxruntime has no provider for {target.type}")
    return [CPU_PROVIDER], (f"the onnx: feature teacher runs on the CPU: {why}; its features are copied to {device} "
                            "every step")


class OnnxFeatureTeacher(nn.Module):
    """The ``features_<stride>`` outputs of an ONNX stereo teacher (module doc), for both eyes.

    The left image's features come from the pair (left, right); the right image's
    from (right, left): the feature network of a stereo model runs on each image
    alone (shared weights), before the two meet in the cost volume, so swapping
    the inputs gives the right view's features. Both pairs go in *one* batch
    (left = [L; R], right = [R; L]), so the teacher runs once per training step;
    only the feature outputs are fetched. A feature network (input ``left`` alone)
    gets [L; R]. Each output's stride is checked against its name on a probe
    (64×64, or the graph's static size). Runs in onnxruntime on the training device:
    on ``cuda`` with the CUDA provider, the torch tensors are bound to the session
    in place (IO binding: no copy through host memory); else on the CPU, saying so
    once (:func:`onnx_feature_providers`). No gradient.
    """

    def __init__(self, path: Path, device: str = "cpu") -> None:
        super().__init__()
        import onnxruntime as ort

        self.path = path
        providers, note = onnx_feature_providers(device, ort.get_available_providers())
        self.session = ort.InferenceSession(str(path), providers=providers)
        on_cuda = CUDA_PROVIDER in self.session.get_providers()
        if providers[0] != CPU_PROVIDER and not on_cuda:
            note = (f"the onnx: feature teacher runs on the CPU: onnxruntime could not start CUDA (providers in use: "
                    f"{', '.join(self.session.get_providers())}); its features are copied to {device} every step")
        if note:
            warnings.warn(note, RuntimeWarning, stacklevel=2)  # the teacher is built once per run: said once
        self.cuda_device_id = (torch.device(device).index or 0) if on_cuda else None
        inputs = {i.name: i for i in self.session.get_inputs()}
        outputs = {o.name: o for o in self.session.get_outputs()}
        if sorted(inputs) not in (["left", "right"], ["left"]):
            raise ValueError(f"feature teacher {path}: inputs {sorted(inputs)}, expected left and right (a stereo "
                             "teacher) or left alone (a feature network)")
        self.pair_inputs = "right" in inputs
        named = {s: n for s, n in ONNX_FEATURE_OUTPUTS.items() if n in outputs}
        if not named:
            hint = " (rename 'features' to features_<stride>)" if "features" in outputs else ""
            raise ValueError(f"feature teacher {path}: no output named {', '.join(ONNX_FEATURE_OUTPUTS.values())}"
                             f"{hint}; outputs {sorted(outputs)}")
        self.channels: dict[int, int] = {}
        for stride, name in named.items():
            channels = outputs[name].shape[1]
            if not isinstance(channels, int):
                raise ValueError(f"feature teacher {path}: the channel count of {name!r} must be static")
            self.channels[stride] = channels
        self.strides = tuple(self.channels)
        self.output_names = [named[s] for s in self.strides]
        self.output_dtypes = [ONNX_OUTPUT_DTYPES.get(outputs[n].type) for n in self.output_names]
        height, width = inputs["left"].shape[2:]
        # A graph traced at one size (FoundationStereo's resizes for its ViT are) takes only that size.
        self.input_size = (height, width) if isinstance(height, int) and isinstance(width, int) else None
        self._probe()

    def _probe(self) -> None:
        h, w = self.input_size or (64, 64)
        x = np.zeros((1, 3, h, w), np.float32)
        feeds = {"left": x, "right": x} if self.pair_inputs else {"left": x}
        for stride, feat in zip(self.strides, self.session.run(self.output_names, feeds)):
            if feat.shape[-2:] != (h // stride, w // stride):
                raise ValueError(f"feature teacher {self.path}: 'features_{stride}' is {feat.shape[-2:]} for a "
                                 f"{h}x{w} input, not at stride {stride}")

    def train(self, mode: bool = True) -> "OnnxFeatureTeacher":
        return super().train(False)

    @torch.no_grad()
    def forward(self, images: torch.Tensor) -> dict[int, torch.Tensor]:
        """(2B, 3, H, W): left images first, then right -> ``{stride: (2B, C_s, H/s, W/s)}``."""
        if self.input_size is not None and tuple(images.shape[-2:]) != self.input_size:
            h, w = self.input_size
            raise ValueError(f"feature teacher {self.path} takes {h}x{w} images (its graph has that static size), "
                             f"got {images.shape[-2]}x{images.shape[-1]} (the training crop, padded to 32): export it "
                             f"at --height {images.shape[-2]} --width {images.shape[-1]}, or train with --crop {h} {w}")
        b = images.shape[0] // 2
        if self.cuda_device_id is not None and images.is_cuda:
            return self._run_bound(images.detach().float().contiguous())
        x = images.detach().float().cpu().numpy()
        feeds = {"left": np.ascontiguousarray(x)}  # [L; R]
        if self.pair_inputs:
            feeds["right"] = np.ascontiguousarray(np.concatenate([x[b:], x[:b]]))  # [R; L]
        feats = self.session.run(self.output_names, feeds)
        return {s: torch.from_numpy(f).to(images.device) for s, f in zip(self.strides, feats)}

    def _run_bound(self, left: torch.Tensor) -> dict[int, torch.Tensor]:
        """One session run on the GPU: the (2B, 3, H, W) float32 CUDA tensor [L; R] (and [R; L]) bound as
        inputs, the outputs written straight into new CUDA tensors."""
        b, h, w = left.shape[0] // 2, left.shape[2], left.shape[3]
        device = self.cuda_device_id
        binding = self.session.io_binding()
        inputs = {"left": left}
        if self.pair_inputs:
            inputs["right"] = torch.cat([left[b:], left[:b]]).contiguous()
        for name, tensor in inputs.items():
            binding.bind_input(name, "cuda", device, np.float32, tuple(tensor.shape), tensor.data_ptr())
        feats = {}
        for stride, name, dtypes in zip(self.strides, self.output_names, self.output_dtypes):
            if dtypes is None:
                raise ValueError(f"feature teacher {self.path}: {name!r} must be float32 or float16 on the GPU")
            out = torch.empty((2 * b, self.channels[stride], h // stride, w // stride), dtype=dtypes[0],
                              device=left.device)
            binding.bind_output(name, "cuda", device, dtypes[1], tuple(out.shape), out.data_ptr())
            feats[stride] = out
        # onnxruntime works on its own CUDA stream: the inputs torch queued must be written first.
        torch.cuda.current_stream(left.device).synchronize()
        self.session.run_with_iobinding(binding)
        binding.synchronize_outputs()  # the outputs are written before torch reads them
        return feats


def load_feature_teacher(spec: str, device: str = "cpu") -> FeatureTeacher | StereoFeatureTeacher | OnnxFeatureTeacher:
    """``torch:CKPT`` -> :class:`StereoFeatureTeacher`; ``onnx:FILE`` -> :class:`OnnxFeatureTeacher`;
    ``hf:DIR`` -> :class:`FeatureTeacher` (DIR is a local transformers folder, never downloaded)."""
    if spec.startswith("onnx:") and len(spec) > 5:
        path = Path(spec[5:]).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"feature teacher {path}: no such ONNX file")
        try:
            return OnnxFeatureTeacher(path, device)
        except ImportError as exc:
            raise ImportError(f"the onnx: feature teacher needs onnxruntime ({exc})") from exc
    if spec.startswith("torch:") and len(spec) > 6:
        from stereo_data_engine.student.checkpoint import CheckpointError, load_student

        path = Path(spec[6:]).expanduser()
        if not path.is_dir():
            raise FileNotFoundError(f"feature teacher {path}: not a student checkpoint folder")
        try:
            return StereoFeatureTeacher(load_student(path))
        except CheckpointError as err:
            raise ValueError(f"feature teacher: {err}") from None
    if not spec.startswith("hf:") or len(spec) == 3:
        raise ValueError(
            f"--feature-teacher must be torch:CKPT (a stereo checkpoint folder), onnx:FILE (a stereo teacher with "
            f"features_4 ... features_32 outputs) or hf:DIR (a local Depth Anything V2 folder), got {spec!r}"
        )
    path = Path(spec[3:]).expanduser()
    if not path.is_dir():
        raise FileNotFoundError(f"feature teacher folder {path} does not exist")
    config_file = path / "config.json"
    if not config_file.is_file():
        raise FileNotFoundError(f"feature teacher {path} is not a transformers model folder (no config.json)")
    try:
        model_type = json.loads(config_file.read_text()).get("model_type")
    except (json.JSONDecodeError, AttributeError):
        raise ValueError(f"feature teacher {config_file} is not a JSON object") from None
    if model_type != "depth_anything":
        raise ValueError(
            f"feature teacher {path} holds a {model_type!r} model; expected a Depth Anything V2 checkpoint "
            "(model_type 'depth_anything')"
        )
    try:
        from transformers import AutoModelForDepthEstimation
    except ImportError as exc:
        raise ImportError(f"the feature teacher needs transformers ({exc}); pip install '.[models]'") from exc
    try:
        model = AutoModelForDepthEstimation.from_pretrained(str(path), local_files_only=True)
    except (OSError, ValueError) as exc:
        raise ValueError(f"feature teacher {path}: cannot load the model ({str(exc).splitlines()[0]})") from None
    mean, std = IMAGENET_MEAN, IMAGENET_STD
    processor = path / "preprocessor_config.json"
    if processor.is_file():  # the normalisation the checkpoint was trained with
        pre = json.loads(processor.read_text())
        mean, std = tuple(pre.get("image_mean", mean)), tuple(pre.get("image_std", std))
    return FeatureTeacher(model, mean, std)
