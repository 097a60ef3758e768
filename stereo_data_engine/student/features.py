"""Feature pyramid (backbone + upsampling path) and the refiner's context network.

The backbone is a timm model built with ``pretrained=False`` (nothing is ever
downloaded) or, for tests, a small pure-torch CNN. Weights the user has locally
are loaded with :func:`load_backbone_weights`.
"""

from __future__ import annotations

import re
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from .config import RefinerConfig, StudentConfig

# timm output stages at strides 4, 8, 16, 32 (checked after building).
_TIMM_OUT_INDICES = {"edgenext_small": (0, 1, 2, 3), "mobilenetv2_100": (1, 2, 3, 4)}
TINY_CHANNELS = (16, 24, 32, 48)


def conv_bn_relu(cin: int, cout: int, kernel: int = 3, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, kernel, stride, kernel // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)
    )


class TinyBackbone(nn.Module):
    """Five stride-2 convolutions; returns the stride 4, 8, 16, 32 maps ``TINY_CHANNELS``."""

    def __init__(self) -> None:
        super().__init__()
        c = TINY_CHANNELS
        self.stem = conv_bn_relu(3, c[0], stride=2)
        self.stages = nn.ModuleList([conv_bn_relu(c[0], c[0], stride=2)])
        self.stages.extend(conv_bn_relu(a, b, stride=2) for a, b in zip(c[:-1], c[1:]))

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x, out = self.stem(x), []
        for stage in self.stages:
            x = stage(x)
            out.append(x)
        return out


def import_timm():
    """``import timm`` with an install hint (timm needs torchvision; install
    both with the matching torch, see the README's set-up)."""
    try:
        import timm
    except ImportError as exc:
        raise ImportError(
            f"the timm backbones need timm and torchvision ({exc}); install them with `pip install '.[train]'`"
        ) from exc
    return timm


def build_backbone(name: str) -> tuple[nn.Module, tuple[int, ...]]:
    """Backbone returning 4 maps at strides 4, 8, 16, 32, and their channels."""
    if name == "tiny":
        return TinyBackbone(), TINY_CHANNELS
    if name not in _TIMM_OUT_INDICES:
        raise ValueError(f"unknown backbone {name!r}; expected 'tiny' or one of {sorted(_TIMM_OUT_INDICES)}")
    timm = import_timm()
    model = timm.create_model(name, pretrained=False, features_only=True, out_indices=_TIMM_OUT_INDICES[name])
    if tuple(model.feature_info.reduction()) != (4, 8, 16, 32):
        raise RuntimeError(f"{name}: expected strides (4, 8, 16, 32), got {model.feature_info.reduction()}")
    return model, tuple(model.feature_info.channels())


class FeatureNetwork(nn.Module):
    """Backbone + top-down path to ``config.feature_channels`` at 1/4, 1/8, 1/16, 1/32.

    Each finer level upsamples the coarser output (transposed conv to the
    backbone's width there), concatenates the backbone map and fuses it with a
    3×3 conv, like the released student's deconv-concat path. Outputs are linear
    (no norm/activation): they feed the correlation and the distillation loss.

    Input (B, 3, H, W) normalised, H and W multiples of 32;
    output [(B, c_s, H/s, W/s) for s in 4, 8, 16, 32].
    """

    def __init__(self, config: StudentConfig) -> None:
        super().__init__()
        self.backbone, self.backbone_channels = build_backbone(config.backbone)
        b, c = self.backbone_channels, config.feature_channels
        # At 1/32 the backbone map is used as is when the widths agree.
        self.top = nn.Identity() if b[3] == c[3] else nn.Conv2d(b[3], c[3], 1)
        self.up = nn.ModuleList(
            nn.Sequential(nn.ConvTranspose2d(c[i + 1], b[i], 4, 2, 1, bias=False), nn.BatchNorm2d(b[i]), nn.ReLU(True))
            for i in range(3)
        )
        self.fuse = nn.ModuleList(nn.Conv2d(2 * b[i], c[i], 3, padding=1) for i in range(3))

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        maps = list(self.backbone(x))
        out = [self.top(maps[3])]
        for i in (2, 1, 0):
            out.insert(0, self.fuse[i](torch.cat([self.up[i](out[0]), maps[i]], 1)))
        return out


class ContextNetwork(nn.Module):
    """Two convolutions on the left 1/4 feature: initial hidden state and context.

    (B, c4, H, W) -> h0 (B, hidden, H, W) in (-1, 1), context (B, context, H, W) >= 0.
    """

    def __init__(self, in_channels: int, cfg: RefinerConfig) -> None:
        super().__init__()
        self.conv1 = conv_bn_relu(in_channels, cfg.context_mid)
        # The second convolution as two output heads (not one split): prunable independently.
        self.to_hidden = nn.Conv2d(cfg.context_mid, cfg.hidden, 3, padding=1)
        self.to_context = nn.Conv2d(cfg.context_mid, cfg.context, 3, padding=1)

    def forward(self, feature: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.conv1(feature)
        return torch.tanh(self.to_hidden(x)), F.relu(self.to_context(x))


# --- local weights ---------------------------------------------------------------------
def _read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        state = load_file(str(path))
    else:
        state = torch.load(path, map_location="cpu", weights_only=True)
    for key in ("state_dict", "model", "state_dict_ema"):  # common wrappers of training scripts
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
            break
    if not isinstance(state, dict):
        raise ValueError(f"{path}: expected a state dict, got {type(state).__name__}")
    return {k.removeprefix("module."): v for k, v in state.items() if isinstance(v, torch.Tensor)}


def load_backbone_weights(backbone: nn.Module, path: str | Path) -> list[str]:
    """Load a local timm checkpoint (``.safetensors`` or a weights-only torch file)
    into a backbone from :func:`build_backbone`; returns the ignored checkpoint keys
    (classifier head, final norm).

    Accepts the keys of the full timm model (``stages.0.blocks...``) as well as
    those of the ``features_only`` wrapper (``stages_0.blocks...``). Every
    backbone tensor must be found with the right shape, else ``ValueError``
    naming the keys.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"backbone weights not found: {path}")
    source = _read_state_dict(path)
    target = backbone.state_dict()
    loaded, missing, wrong_shape = {}, [], []
    for key, tensor in target.items():
        # features_only flattens top-level sequences: "stages.0." becomes "stages_0.".
        candidates = (key, re.sub(r"^([A-Za-z]+)_(\d+)\.", r"\1.\2.", key))
        found = next((c for c in candidates if c in source), None)
        if found is None:
            missing.append(key)
        elif source[found].shape != tensor.shape:
            wrong_shape.append(f"{key}: checkpoint {tuple(source[found].shape)} vs model {tuple(tensor.shape)}")
        else:
            loaded[key] = source.pop(found)
    if missing or wrong_shape:
        raise ValueError(
            f"{path} does not fit the backbone: {len(missing)} missing keys {missing[:8]}, "
            f"{len(wrong_shape)} shape mismatches {wrong_shape[:8]}"
        )
    backbone.load_state_dict(loaded)
    return sorted(source)
