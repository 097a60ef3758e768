"""Typed, frozen configuration of a curation run.

The CLI maps its options onto :class:`CurateConfig`; everything below the CLI
takes this object, never an argparse/typer namespace. ``output_fingerprint``
covers exactly the fields that change what is written, so resuming with a
different ``--workers`` is fine while a different threshold is refused.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, fields

from .conventions import DEFAULT_DISP_SCALE, RIGS


@dataclass(frozen=True)
class CurateConfig:
    # sampling
    stride: int | None = None  # None: 10 for videos (the paper's), 1 for image-pair folders
    max_frames: int | None = None  # per source, after striding
    start_s: float | None = None
    end_s: float | None = None
    # sources
    layout: str = "sbs"
    swap_eyes: bool = False
    right: str | None = None
    calib: str | None = None
    fov_deg: float = 60.0
    # "parallel": infinity at disparity 0 (sky supervised there, + disp_shift_px);
    # "unknown"/"converged": sky flagged, not supervised. Calibrated sources are parallel.
    rig: str = "unknown"
    # gates
    min_sharpness: float = 15.0
    min_relative_sharpness: float = 0.4
    min_frame_change: float = 0.5
    max_vertical_error: float = 1.0
    min_matches: int = 30
    negative_disparity: str = "shift"  # or "reject"
    max_disparity: int = 256
    # backends
    teacher: str = "sgbm"
    mono: str = "none"
    mono_output: str = "auto"  # "depth" | "inverse" | "auto" (hf: from the config; files: depth; onnx: inverse)
    sky: str = "heuristic"
    sky_label: str | None = None  # class name or id of sky for segmentation models (default: id2label's "sky")
    # masks and keep decision
    # Local plane fits over normal_window_px (see normals.compare_local_planes);
    # a pixel is consistent when the planes' normals differ by < threshold or
    # the planes themselves by < tolerance px across the window, and its cell
    # departs from its plane as the mono's does (within residual px).
    normal_threshold_deg: float = 30.0
    normal_window_px: int = 28
    normal_tolerance_px: float = 0.5
    normal_residual_px: float = 1.0  # max |teacher - mono| departure from the local plane, per cell
    min_consistent: float = 0.6
    min_valid: float = 0.3
    max_sky: float = 0.9
    # output
    image_format: str = "jpg"
    jpeg_quality: int = 95
    disp_scale: float = DEFAULT_DISP_SCALE
    samples_per_shard: int = 1000
    # Frames rejected after the models go to rejected-XXXXXX.tar (same members
    # as kept samples) so that `sde refilter` can re-decide them.
    keep_rejected: bool = False
    # execution (not part of the fingerprint)
    workers: int = 1
    batch_size: int = 4
    device: str = "auto"
    executor: str = "local"  # or "ray"
    ray_address: str | None = None
    max_retries: int = 2  # attempts after the first, per shard
    unit_timeout_s: float | None = None  # per shard; None = no limit
    overwrite: bool = False

    _NOT_OUTPUT = ("workers", "batch_size", "device", "executor", "ray_address", "max_retries", "unit_timeout_s", "overwrite")

    def __post_init__(self) -> None:
        checks = [
            (self.stride is None or self.stride >= 1, f"--stride must be >= 1, got {self.stride}"),
            (self.max_frames is None or self.max_frames >= 1, f"--max-frames must be >= 1, got {self.max_frames}"),
            (self.start_s is None or self.start_s >= 0, f"--start must be >= 0, got {self.start_s}"),
            (
                self.start_s is None or self.end_s is None or self.end_s > self.start_s,
                f"--end ({self.end_s}) must be after --start ({self.start_s})",
            ),
            (1.0 <= self.fov_deg < 179.0, f"--fov-deg must be in [1, 179), got {self.fov_deg}"),
            (self.rig in RIGS, f"--rig must be one of {', '.join(RIGS)}, got {self.rig!r}"),
            (0.0 < self.normal_threshold_deg < 180.0, f"--normal-threshold must be in (0, 180), got {self.normal_threshold_deg}"),
            (0.0 <= self.min_consistent <= 1.0, f"--min-consistent must be in [0, 1], got {self.min_consistent}"),
            (0.0 <= self.min_valid <= 1.0, f"--min-valid must be in [0, 1], got {self.min_valid}"),
            (0.0 <= self.max_sky <= 1.0, f"--max-sky must be in [0, 1], got {self.max_sky}"),
            (self.max_vertical_error > 0, f"--max-vertical-error must be > 0, got {self.max_vertical_error}"),
            (self.negative_disparity in ("shift", "reject"), f"--negative-disparity must be shift or reject, got {self.negative_disparity!r}"),
            (16 <= self.max_disparity <= 1024, f"--max-disparity must be in [16, 1024], got {self.max_disparity}"),
            (self.mono_output in ("auto", "depth", "inverse"), f"--mono-output must be auto, depth or inverse, got {self.mono_output!r}"),
            (self.image_format in ("jpg", "png"), f"--image-format must be jpg or png, got {self.image_format!r}"),
            (1 <= self.jpeg_quality <= 100, f"--jpeg-quality must be in [1, 100], got {self.jpeg_quality}"),
            (self.disp_scale > 0, f"--disp-scale must be > 0, got {self.disp_scale}"),
            # disp.png holds round(d * scale) in 16 bits and d stays below --max-disparity.
            (
                not self.disp_scale > 0 or self.disp_scale * self.max_disparity <= 65535,
                f"--disp-scale {self.disp_scale:g} x --max-disparity {self.max_disparity} = "
                f"{self.disp_scale * self.max_disparity:g} does not fit disp.png's 16 bits (65535): lower --disp-scale "
                f"to at most {65535 / self.max_disparity:g} or --max-disparity to at most "
                f"{int(65535 // self.disp_scale // 16 * 16) if self.disp_scale > 0 else 0}",
            ),
            (self.samples_per_shard >= 1, f"--samples-per-shard must be >= 1, got {self.samples_per_shard}"),
            (self.workers >= 1, f"--workers must be >= 1, got {self.workers}"),
            (self.batch_size >= 1, f"--batch-size must be >= 1, got {self.batch_size}"),
            (self.executor in ("local", "ray"), f"--executor must be local or ray, got {self.executor!r}"),
            (self.max_retries >= 0, f"--max-retries must be >= 0, got {self.max_retries}"),
            (self.unit_timeout_s is None or self.unit_timeout_s > 0, f"--unit-timeout must be > 0, got {self.unit_timeout_s}"),
            (0.0 <= self.min_relative_sharpness < 1.0, f"--min-relative-sharpness must be in [0, 1), got {self.min_relative_sharpness}"),
            (isinstance(self.normal_window_px, int) and 3 <= self.normal_window_px <= 256,
             f"--normal-window must be an integer in [3, 256] px, got {self.normal_window_px}"),
            (0.0 <= self.normal_tolerance_px <= 16.0, f"--normal-tolerance must be in [0, 16] px, got {self.normal_tolerance_px}"),
            (0.0 < self.normal_residual_px <= 64.0, f"--normal-residual must be in (0, 64] px, got {self.normal_residual_px}"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)

    def stride_for(self, source_kind: str) -> int:
        if self.stride is not None:
            return self.stride
        return 1 if source_kind == "image-folder" else 10

    def output_options(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name not in self._NOT_OUTPUT}

    def output_fingerprint(self) -> str:
        blob = json.dumps(self.output_options(), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]

    def to_json(self) -> dict:
        return asdict(self)
