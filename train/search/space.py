"""The candidate space: which block specs may replace each reference block, and user restrictions of it.

The reference filter is already split into blocks at its channel transitions:
``config.cost_filter`` is that split (the disparity transformer is one block) and
skips are wiring of :class:`stereo_data_engine.student.cost_filter.CostFilter`, so block ``i`` can be
replaced by any spec with the same signature ``(in_channels, out_channels, resample)``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from stereo_data_engine.student.config import BLOCK_KINDS, BlockSpec, StudentConfig

REFERENCE = "reference"  # name of the zero-Δ candidate of every block
TRANSFORMER_LAYERS = (1, 2, 3, 4, 5, 6)
TRANSFORMER_HEADS = (2, 4)
TRANSFORMER_FFN = (2, 4)
CONV_WIDTH_FACTORS = (0.5, 1.0, 2.0)
APC_DISP_KERNELS = (3, 9, 17)


def candidate_name(spec: BlockSpec) -> str:
    """A short, dot-free, unique name of a spec *within its block* (the signature is the
    block's): kind plus the fields that vary, e.g. ``apc-d9``, ``conv3d-m16``, ``dt-l2-h4-f2``."""
    if spec.kind == "disp_transformer":
        return f"dt-l{spec.layers}-h{spec.heads}-f{spec.ffn_ratio}"
    parts = [spec.kind]
    if spec.kind == "apc":
        parts.append(f"d{spec.disp_kernel}")
    if spec.mid_channels:
        parts.append(f"m{spec.mid_channels}")
    default_kernel = 4 if spec.kind == "deconv3d" and spec.resample == "up" else 3
    if spec.kernel != default_kernel:
        parts.append(f"k{spec.kernel}")
    return "-".join(parts)


def candidate_specs(spec: BlockSpec) -> list[BlockSpec]:
    """The candidate space of one block: specs with its signature, the reference itself excluded.

    Transformer block: 1–6 layers × 2 or 4 heads × FFN 2× or 4× (combinations whose
    head width is not even are skipped). Any other block: 3D convolution with 0.5×,
    1× and 2× internal width (two K=3 convolutions), axial-planar convolution with
    disparity kernel 3, 9 or 17 at 1× or 0.5× internal width (the paper's APC
    widths), a residual 3D block at 1× or 0.5× width, feature-guided excitation
    (same-scale blocks only: it cannot resample) and, for ``up`` blocks, a K=4
    transposed convolution (the paper's 3D deconv). A 1× internal width is written
    ``mid_channels=0`` for apc/res3d, so the reference block is never a duplicate.
    """
    cin, cout, resample = spec.signature
    out: list[BlockSpec] = []

    def add(**fields) -> None:
        try:
            cand = BlockSpec(in_channels=cin, out_channels=cout, resample=resample, **fields)
        except ValueError:  # e.g. a head count that does not divide the width
            return
        if cand != spec and cand not in out:
            out.append(cand)

    if spec.kind == "disp_transformer":
        for layers in TRANSFORMER_LAYERS:
            for heads in TRANSFORMER_HEADS:
                for ffn in TRANSFORMER_FFN:
                    add(kind="disp_transformer", layers=layers, heads=heads, ffn_ratio=ffn)
        return out
    half = max(1, cout // 2)
    for factor in CONV_WIDTH_FACTORS:
        add(kind="conv3d", mid_channels=max(1, round(factor * cout)))
    for kd in APC_DISP_KERNELS:
        for mid in (0, half):  # 1x and 0.5x width between the spatial and disparity convs
            add(kind="apc", disp_kernel=kd, mid_channels=mid)
    add(kind="res3d")
    add(kind="res3d", mid_channels=half)
    if resample == "none":
        add(kind="excite")
    if resample == "up":
        add(kind="deconv3d", kernel=4)
    return out


@dataclass(frozen=True)
class Candidate:
    """One block replacement (``spec``) at cost-filter block ``block``."""

    block: int
    spec: BlockSpec

    @property
    def name(self) -> str:
        return candidate_name(self.spec)

    @property
    def key(self) -> str:
        """``<block>_<name>``: the candidate's directory name under ``RUN/candidates``."""
        return f"{self.block:02d}_{self.name}"


_RESTRICTION_KEYS = {"kinds", "blocks", "exclude"}


def load_restriction(path: str | Path) -> dict:
    """Read a ``--candidates`` file: a JSON object restricting the space.

    Keys (all optional)::

        "kinds":   ["apc", "conv3d"]          only these kinds, in every block
        "blocks":  {"3": ["apc-d9", "res3d"], "5": []}
                                              only these candidate names in these blocks
                                              ([] keeps the reference block there)
        "exclude": ["conv3d-m64", "4:dt-l6-h4-f4"]
                                              names to drop everywhere, or "<block>:<name>"
    Unknown keys or kinds are errors; names are checked against the space in
    :func:`search_space`.
    """
    try:
        data = json.loads(Path(path).read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(data).__name__}")
    unknown = sorted(set(data) - _RESTRICTION_KEYS)
    if unknown:
        raise ValueError(f"{path}: unknown key(s) {unknown}; known: {sorted(_RESTRICTION_KEYS)}")
    kinds = data.get("kinds")
    if kinds is not None:
        if not isinstance(kinds, list) or not all(isinstance(k, str) for k in kinds):
            raise ValueError(f"{path}: 'kinds' must be a list of strings")
        bad = sorted(set(kinds) - set(BLOCK_KINDS))
        if bad:
            raise ValueError(f"{path}: unknown kind(s) {bad}; known: {list(BLOCK_KINDS)}")
    blocks = data.get("blocks", {})
    if not isinstance(blocks, dict) or not all(isinstance(v, list) for v in blocks.values()):
        raise ValueError(f"{path}: 'blocks' must map block indices to lists of candidate names")
    try:
        blocks = {int(k): [str(n) for n in v] for k, v in blocks.items()}
    except ValueError:
        raise ValueError(f"{path}: the keys of 'blocks' must be block indices, got {sorted(blocks)}") from None
    exclude = data.get("exclude", [])
    if not isinstance(exclude, list) or not all(isinstance(n, str) for n in exclude):
        raise ValueError(f"{path}: 'exclude' must be a list of names")
    return {"kinds": kinds, "blocks": blocks, "exclude": exclude}


def search_space(config: StudentConfig, restriction: Mapping | None = None) -> list[Candidate]:
    """Every candidate of every block of ``config.cost_filter`` (references excluded),
    filtered by a :func:`load_restriction` mapping."""
    restriction = restriction or {}
    kinds, blocks = restriction.get("kinds"), dict(restriction.get("blocks") or {})
    exclude = set(restriction.get("exclude") or ())
    n = len(config.cost_filter)
    bad_blocks = sorted(b for b in blocks if not 0 <= b < n)
    if bad_blocks:
        raise ValueError(f"candidate restriction names block(s) {bad_blocks}; the filter has blocks 0..{n - 1}")
    out = []
    for i, spec in enumerate(config.cost_filter):
        space = [Candidate(i, s) for s in candidate_specs(spec)]
        names = {c.name for c in space}
        if i in blocks:
            unknown = sorted(set(blocks[i]) - names - {REFERENCE})
            if unknown:
                raise ValueError(f"block {i} ({spec.kind}) has no candidate(s) {unknown}; its space: {sorted(names)}")
            space = [c for c in space if c.name in blocks[i]]
        if kinds is not None:
            space = [c for c in space if c.spec.kind in kinds]
        out.extend(c for c in space if c.name not in exclude and f"{i}:{c.name}" not in exclude)
    return out
