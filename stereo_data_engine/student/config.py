"""Serialisable description of the student network.

One frozen dataclass tree describes a model completely: a searched cost filter
(any block replaced) or a pruned refiner (new per-layer widths) is still a
``StudentConfig``, and a checkpoint is this config as JSON plus a state dict.

JSON is versioned; unknown keys and unknown versions are errors, never ignored,
so an old reader cannot silently drop a field it does not understand.
"""

from __future__ import annotations

import dataclasses
import json
import typing
from dataclasses import dataclass, field

CONFIG_VERSION = 1

BACKBONES = ("edgenext_small", "mobilenetv2_100", "tiny")
BLOCK_KINDS = ("conv3d", "apc", "deconv3d", "res3d", "excite", "disp_transformer")
RESAMPLES = ("none", "down", "up")
# Kinds that only act at the resolution they are given.
_SAME_SCALE_KINDS = ("excite", "disp_transformer")


@dataclass(frozen=True)
class BlockSpec:
    """One block of the cost filter, (B, in_channels, D, H, W) -> (B, out_channels, D', H', W').

    ``resample``: ``"none"`` keeps D, H, W; ``"down"`` halves all three (stride 2);
    ``"up"`` doubles them. A block is replaceable by any spec with the same
    ``(in_channels, out_channels, resample)`` — its *signature*.

    Kind-specific fields (ignored by the other kinds):
      - ``kernel``: spatial kernel (also the disparity kernel of conv3d/res3d/deconv3d).
      - ``disp_kernel``: the disparity kernel Kd of ``apc`` (axial-planar: K×K×1 then 1×1×Kd).
      - ``mid_channels``: internal width (0 = out_channels) of conv3d (two convs when set),
        apc (width between its spatial and disparity convs), res3d, and the gate of excite.
      - ``layers``, ``heads``, ``ffn_ratio``: the disparity transformer.
    """

    kind: str
    in_channels: int
    out_channels: int
    resample: str = "none"
    kernel: int = 3
    disp_kernel: int = 3
    mid_channels: int = 0
    layers: int = 1
    heads: int = 4
    ffn_ratio: int = 4

    def __post_init__(self) -> None:
        where = f"BlockSpec(kind={self.kind!r})"
        if self.kind not in BLOCK_KINDS:
            raise ValueError(f"unknown block kind {self.kind!r}; expected one of {BLOCK_KINDS}")
        if self.resample not in RESAMPLES:
            raise ValueError(f"{where}: resample must be one of {RESAMPLES}, got {self.resample!r}")
        for name in ("in_channels", "out_channels", "kernel", "disp_kernel", "layers", "heads", "ffn_ratio"):
            if getattr(self, name) < 1:
                raise ValueError(f"{where}: {name} must be >= 1, got {getattr(self, name)}")
        if self.mid_channels < 0:
            raise ValueError(f"{where}: mid_channels must be >= 0 (0 = out_channels)")
        if self.kind in _SAME_SCALE_KINDS and self.resample != "none":
            raise ValueError(f"{where}: only resample='none' is supported, got {self.resample!r}")
        if self.kind == "deconv3d" and self.resample == "down":
            raise ValueError(f"{where}: a deconvolution cannot downsample")
        # Odd kernels keep "same" padding exact; an upsampling deconv may use any size.
        if self.kernel % 2 == 0 and not (self.kind == "deconv3d" and self.resample == "up"):
            raise ValueError(f"{where}: kernel must be odd, got {self.kernel}")
        if self.disp_kernel % 2 == 0:
            raise ValueError(f"{where}: disp_kernel must be odd, got {self.disp_kernel}")
        if self.kind == "disp_transformer":
            if self.in_channels != self.out_channels:
                raise ValueError(f"{where}: in_channels must equal out_channels")
            if self.in_channels % self.heads or (self.in_channels // self.heads) % 2:
                raise ValueError(
                    f"{where}: channels ({self.in_channels}) must split into {self.heads} heads of even width"
                )

    @property
    def signature(self) -> tuple[int, int, str]:
        """What a replacement must keep: (in_channels, out_channels, resample)."""
        return (self.in_channels, self.out_channels, self.resample)


@dataclass(frozen=True)
class RefinerConfig:
    """Widths of the ConvGRU refiner; every prunable layer has its own field.

    Recurrence constraint for pruning: ``hidden`` is the width of h(k-1) and h(k)
    both, so it changes as one. The lookup width (fixed by ``corr_radius``,
    ``corr_levels`` and the volume) and the head outputs (1 and 9·16) are not here
    because they are not prunable.
    """

    hidden: int = 128
    context_mid: int = 128  # first context convolution on the 1/4 feature
    context: int = 64  # context features turned into the GRU's gate biases
    corr_widths: tuple[int, int] = (128, 96)  # motion encoder on the looked-up volume
    disp_widths: tuple[int, int] = (64, 32)  # motion encoder on the disparity
    motion: int = 95  # motion features; the disparity is appended (GRU input = motion + 1)
    disp_head: int = 128
    mask_head: int = 128
    iterations: int = 8
    corr_radius: int = 4
    corr_levels: int = 2

    def __post_init__(self) -> None:
        object.__setattr__(self, "corr_widths", tuple(self.corr_widths))
        object.__setattr__(self, "disp_widths", tuple(self.disp_widths))
        for f in dataclasses.fields(self):
            values = getattr(self, f.name)
            for v in values if isinstance(values, tuple) else (values,):
                if v < (0 if f.name == "corr_radius" else 1):
                    raise ValueError(f"RefinerConfig.{f.name} must be positive, got {values}")
        if len(self.corr_widths) != 2 or len(self.disp_widths) != 2:
            raise ValueError("RefinerConfig.corr_widths and disp_widths need exactly two widths")


def _default_filter() -> tuple[BlockSpec, ...]:
    """Hourglass 1/4 -> 1/16 -> 1/4 of the released student's block types."""
    return (
        BlockSpec("apc", 32, 16, kernel=3, disp_kernel=3),  # stem at 1/4
        BlockSpec("apc", 16, 32, "down", disp_kernel=17),  # 1/8
        BlockSpec("excite", 32, 32),
        BlockSpec("apc", 32, 64, "down", disp_kernel=17),  # 1/16
        BlockSpec("excite", 64, 64),
        BlockSpec("disp_transformer", 64, 64, layers=4, heads=4, ffn_ratio=2),
        BlockSpec("deconv3d", 64, 32, "up", kernel=4),  # 1/8, + skip
        BlockSpec("excite", 32, 32),
        BlockSpec("deconv3d", 32, 16, "up", kernel=4),  # 1/4, + skip
        BlockSpec("conv3d", 16, 16),
    )


def _heavy_filter(volume: int, widths: tuple[int, int, int], disp_kernel: int, layers: int, heads: int,
                  ffn_ratio: int) -> tuple[BlockSpec, ...]:
    """The teacher-like heavy cost filter of the method (§2, §3.2): axial-planar
    convolutions with a long disparity kernel, residual 3D blocks and a disparity
    transformer at 1/16, as an hourglass 1/4 -> 1/16 -> 1/4 of 8 blocks + the transformer."""
    a, b, c = widths
    return (
        BlockSpec("apc", volume, a, disp_kernel=disp_kernel),  # stem at 1/4
        BlockSpec("apc", a, b, "down", disp_kernel=disp_kernel),  # 1/8
        BlockSpec("res3d", b, b),
        BlockSpec("apc", b, c, "down", disp_kernel=disp_kernel),  # 1/16
        BlockSpec("disp_transformer", c, c, layers=layers, heads=heads, ffn_ratio=ffn_ratio),
        BlockSpec("apc", c, b, "up", disp_kernel=disp_kernel),  # 1/8, + skip
        BlockSpec("res3d", b, b),
        BlockSpec("apc", b, a, "up", disp_kernel=disp_kernel),  # 1/4, + skip
        BlockSpec("res3d", a, a),
    )


@dataclass(frozen=True)
class StudentConfig:
    """The whole student. Images enter as 0–255 RGB; ``mean``/``std`` (0–255 units)
    are applied inside the model, so a checkpoint cannot be run with the wrong
    normalisation.

    ``feature_channels``: widths of the feature pyramid at 1/4, 1/8, 1/16, 1/32 after
    the upsampling path (what distillation compares and the volume uses).
    The volume has ``groups + 2 * concat_channels`` channels and ``max_disparity // 4``
    disparities; ``cost_filter[0].in_channels`` must match it.
    """

    backbone: str = "edgenext_small"
    feature_channels: tuple[int, int, int, int] = (224, 192, 320, 304)
    max_disparity: int = 192
    groups: int = 8
    concat_channels: int = 12
    cost_filter: tuple[BlockSpec, ...] = field(default_factory=_default_filter)
    refiner: RefinerConfig = field(default_factory=RefinerConfig)
    mean: tuple[float, float, float] = (123.675, 116.28, 103.53)  # ImageNet, 0–255
    std: tuple[float, float, float] = (58.395, 57.12, 57.375)

    def __post_init__(self) -> None:
        for name in ("feature_channels", "cost_filter", "mean", "std"):  # lists in, tuples kept
            object.__setattr__(self, name, tuple(getattr(self, name)))
        if self.backbone not in BACKBONES:
            raise ValueError(f"unknown backbone {self.backbone!r}; expected one of {BACKBONES}")
        if len(self.feature_channels) != 4 or min(self.feature_channels) < 1:
            raise ValueError(f"feature_channels needs 4 positive widths (1/4..1/32), got {self.feature_channels}")
        if self.groups < 1 or self.feature_channels[0] % self.groups:
            raise ValueError(
                f"feature_channels[0]={self.feature_channels[0]} must be divisible by groups={self.groups}"
            )
        if self.concat_channels < 1:
            raise ValueError("concat_channels must be >= 1")
        if self.max_disparity < 4 or self.max_disparity % 4:
            raise ValueError(f"max_disparity must be a positive multiple of 4, got {self.max_disparity}")
        if len(self.mean) != 3 or len(self.std) != 3 or min(self.std) <= 0:
            raise ValueError("mean and std need 3 values each, std > 0")
        _check_filter(self)

    @property
    def volume_channels(self) -> int:
        return self.groups + 2 * self.concat_channels

    @property
    def num_disparities(self) -> int:
        """Disparity bins of the 1/4-resolution volume: 0 .. max_disparity/4 - 1."""
        return self.max_disparity // 4

    @staticmethod
    def default() -> "StudentConfig":
        """EdgeNeXt-small student after the released Fast-FoundationStereo model: same
        backbone, pyramid widths, max disparity, volume, refiner width and iterations.
        Its searched cost-filter blocks are not published; this hourglass is ours
        (10.7M parameters in all, against the release's 14.6M)."""
        return StudentConfig()

    @staticmethod
    def heavy() -> "StudentConfig":
        """The search reference: the default student with a heavy, teacher-like cost
        filter (APC with Kd = 17, residual 3D blocks, a 4-layer disparity transformer;
        widths 32/64/128) that the blockwise search cuts down to a time budget."""
        return dataclasses.replace(StudentConfig(), cost_filter=_heavy_filter(32, (32, 64, 128), 17, 4, 4, 4))

    @staticmethod
    def tiny_heavy() -> "StudentConfig":
        """:meth:`tiny` with a heavy filter of the same structure as :meth:`heavy` (CPU tests)."""
        return dataclasses.replace(StudentConfig.tiny(), cost_filter=_heavy_filter(12, (16, 24, 32), 9, 2, 2, 4))

    @staticmethod
    def tiny() -> "StudentConfig":
        """A ~170k-parameter model for CPU tests; uses every block kind."""
        return StudentConfig(
            backbone="tiny",
            feature_channels=(16, 16, 24, 32),
            max_disparity=32,
            groups=4,
            concat_channels=4,
            cost_filter=(
                BlockSpec("apc", 12, 8, disp_kernel=3),
                BlockSpec("conv3d", 8, 16, "down", mid_channels=8),
                BlockSpec("excite", 16, 16),
                BlockSpec("res3d", 16, 16, "down"),
                BlockSpec("disp_transformer", 16, 16, layers=1, heads=2, ffn_ratio=2),
                BlockSpec("deconv3d", 16, 16, "up", kernel=4),
                BlockSpec("apc", 16, 8, "up", disp_kernel=3),
                BlockSpec("res3d", 8, 8),
            ),
            refiner=RefinerConfig(
                hidden=16, context_mid=16, context=8, corr_widths=(16, 16), disp_widths=(8, 8),
                motion=15, disp_head=16, mask_head=16, iterations=2, corr_radius=2, corr_levels=2,
            ),
        )

    # --- JSON -----------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {"version": CONFIG_VERSION, **dataclasses.asdict(self)}

    def to_json(self, indent: int | None = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent)

    @staticmethod
    def from_dict(data: typing.Mapping) -> "StudentConfig":
        if not isinstance(data, typing.Mapping):
            raise ValueError(f"a student config must be a JSON object, got {type(data).__name__}")
        data = dict(data)
        version = data.pop("version", None)
        if version != CONFIG_VERSION:
            raise ValueError(
                f"unknown student config version {version!r}; this code reads version {CONFIG_VERSION}"
            )
        return _build(StudentConfig, data, "StudentConfig")

    @staticmethod
    def from_json(text: str) -> "StudentConfig":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise ValueError(f"student config is not valid JSON: {err}") from None
        return StudentConfig.from_dict(data)


def block_levels(specs: tuple[BlockSpec, ...]) -> list[int]:
    """Pyramid level of each cost-filter block's input (0 = 1/4, 1 = 1/8, ...).

    Checks the hourglass wiring: channels chain block to block, every ``up`` block
    has a pending ``down`` block (whose input is its skip) with matching channels,
    and the filter ends at 1/4.
    """
    if not specs:
        raise ValueError("cost_filter needs at least one block")
    levels, skips, level = [], [], 0
    channels = specs[0].in_channels if isinstance(specs[0], BlockSpec) else None
    for i, spec in enumerate(specs):
        if not isinstance(spec, BlockSpec):
            raise ValueError(f"cost_filter[{i}] must be a BlockSpec, got {type(spec).__name__}")
        if spec.in_channels != channels:
            raise ValueError(
                f"cost_filter[{i}].in_channels={spec.in_channels}, but the previous block gives {channels}"
            )
        levels.append(level)
        if spec.resample == "down":
            skips.append((i, spec.in_channels))
            level += 1
            if level > 3:
                raise ValueError(f"cost_filter[{i}] goes below 1/32; inputs are only padded to multiples of 32")
        elif spec.resample == "up":
            if not skips:
                raise ValueError(f"cost_filter[{i}] upsamples above 1/4 (no matching 'down' block)")
            j, skip_channels = skips.pop()
            if skip_channels != spec.out_channels:
                raise ValueError(
                    f"cost_filter[{i}] (up) gives {spec.out_channels} channels but its skip, the input "
                    f"of cost_filter[{j}], has {skip_channels}"
                )
            level -= 1
        channels = spec.out_channels
    if skips:
        raise ValueError(f"cost_filter ends below 1/4: 'down' blocks {[j for j, _ in skips]} are never undone")
    return levels


def _check_filter(config: StudentConfig) -> None:
    levels = block_levels(config.cost_filter)
    if config.cost_filter[0].in_channels != config.volume_channels:
        raise ValueError(
            f"cost_filter[0].in_channels={config.cost_filter[0].in_channels} must equal the volume's "
            f"groups + 2*concat_channels = {config.volume_channels}"
        )
    deepest = max(levels[i] + (s.resample == "down") for i, s in enumerate(config.cost_filter))
    if config.num_disparities % (2**deepest):
        raise ValueError(
            f"max_disparity/4 = {config.num_disparities} must be divisible by 2**{deepest} "
            f"(the cost filter halves the disparity axis {deepest} times)"
        )


# --- strict dict -> dataclass ------------------------------------------------------------
def _build(cls, data: typing.Mapping, where: str):
    if not isinstance(data, typing.Mapping):
        raise ValueError(f"{where} must be a JSON object, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"unknown key(s) {unknown} in {where}; known keys: {sorted(known)}")
    kwargs = {name: _convert(hints[name], value, f"{where}.{name}") for name, value in data.items()}
    try:
        return cls(**kwargs)
    except TypeError as err:  # a missing required field
        raise ValueError(f"{where}: {err}") from None


def _convert(hint, value, where: str):
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        return _build(hint, value, where)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{where} must be a list, got {value!r}")
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ValueError(f"{where} must have {len(args)} entries, got {len(value)}")
        return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{where} must be a number, got {value!r}")
        return float(value)
    if hint in (int, str, bool):
        if not isinstance(value, hint) or (hint is int and isinstance(value, bool)):
            raise ValueError(f"{where} must be {hint.__name__}, got {value!r}")
        return value
    raise TypeError(f"{where}: unsupported field type {hint!r}")  # a bug in this file, not in the JSON
