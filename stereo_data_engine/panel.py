"""``sde inspect``: one picture of a sample for a person to look at.

Panel (2 rows × 3): left | right | disparity (turbo colour map, black = no
label) / teacher normals | monocular normals | mask over the left image
(green consistent, red labelled but inconsistent, blue sky, yellow
sky-undecided: left unlabelled, grey no label).

Teacher normals are recomputed from ``disp.png`` and the sample's ``K``; the
monocular normals by re-running the run's monocular backend on the left
image (``files:`` backends just read their map again), so shards need not
carry debug members. Both are the local-plane normals the check compared
(window ``normal_window_px`` of the metadata; the mono aligned to the label
by the same scale-and-shift fit), not per-pixel ones.
"""

from __future__ import annotations

import json
import re
import tarfile
from pathlib import Path

import cv2
import numpy as np
import pyarrow.dataset as ds

from .conventions import MaskFlag, decode_disparity
from .align import apply_scale_shift, fit_scale_shift
from .normals import local_plane_normals

KEY_RE = re.compile(r"^[A-Za-z0-9-]+_[0-9]{6,}$")


class PanelError(RuntimeError):
    pass


def read_sample(out_dir: Path, key: str) -> dict[str, bytes]:
    """The members of sample ``key`` (extension → bytes), found through the
    frames parquet. Reads the tar as data; never extracts."""
    if not KEY_RE.match(key):
        raise PanelError(f"{key!r} is not a sample key (expected <source-name>_<6-digit frame index>)")
    files = sorted(str(p) for p in Path(out_dir).glob("shard-*.frames.parquet"))
    if not files:
        raise PanelError(f"{out_dir}: no shard-*.frames.parquet files")
    table = ds.dataset(files, format="parquet").to_table(
        columns=["key", "status", "reason", "shard_id"], filter=ds.field("key") == key
    )
    if table.num_rows == 0:
        raise PanelError(f"{out_dir}: no frame with key {key}")
    row = table.to_pylist()[0]
    if row["status"] != "kept":
        raise PanelError(f"{key} was {row['status']} ({row['reason']}); only kept frames have samples")
    tar_path = Path(out_dir) / f"shard-{row['shard_id']:06d}.tar"
    members: dict[str, bytes] = {}
    with tarfile.open(tar_path, "r:") as tf:
        for m in tf:
            if m.isfile() and m.name.startswith(key + "."):
                members[m.name[len(key) + 1 :]] = tf.extractfile(m).read()  # type: ignore[union-attr]
    if "json" not in members:
        raise PanelError(f"{tar_path.name}: sample {key} is listed as kept but not in the tar")
    return members


def colorize_disparity(disp: np.ndarray, vmax: float) -> np.ndarray:
    """float ``(H, W)`` → uint8 RGB (turbo, 0..vmax px); unknown (non-finite) black.

    The one colour convention of disparity pictures (``sde inspect``, ``sde eval`` panels)."""
    known = np.isfinite(disp)
    scaled = np.clip(np.where(known, disp, 0) / max(vmax, 1e-6), 0, 1)
    rgb = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[:, :, ::-1].copy()
    rgb[~known] = 0
    return rgb


def _normals_rgb(n: np.ndarray) -> np.ndarray:
    img = ((np.nan_to_num(n, nan=-1.0) + 1.0) * 127.5).clip(0, 255).astype(np.uint8)
    img[~np.isfinite(n).all(axis=2)] = 0
    return img


def _label(img: np.ndarray, text: str) -> np.ndarray:
    img = img.copy()
    cv2.putText(img, text, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def _mono_normals(out_dir: Path, meta: dict, left: np.ndarray, K: np.ndarray, disp: np.ndarray,
                  window: int, sky: np.ndarray) -> np.ndarray | None:
    spec = meta.get("mono", {}).get("spec", "none")
    if spec == "none":
        return None
    from .backends import FrameRef, build_mono

    index_path = Path(out_dir) / "index.json"
    options = json.loads(index_path.read_text())["options"] if index_path.exists() else {}
    mono = build_mono(spec, options.get("mono_output", "auto"))
    out = mono(left, ref=FrameRef(key=meta["key"]))
    values = np.where(np.isfinite(out.values) & (out.values > 0), out.values, np.nan).astype(np.float32)
    inverse = values if out.kind == "inverse" else np.divide(np.float32(1.0), values)
    inverse[sky] = np.nan  # left out of the check, as in the pipeline
    try:  # as the pipeline: aligned to the label, then local planes
        inverse = apply_scale_shift(inverse, fit_scale_shift(inverse, disp, valid=np.isfinite(disp) & (disp > 0)))
    except ValueError:  # too few labels to align: the map's own shape
        pass
    return local_plane_normals(inverse, K, window_px=window)


def render_panel(out_dir: Path, key: str) -> np.ndarray:
    """The panel as uint8 (2H, 3W, 3) RGB."""
    members = read_sample(out_dir, key)
    meta = json.loads(members["json"])
    ext = "png" if "left.png" in members else "jpg"
    left = cv2.cvtColor(cv2.imdecode(np.frombuffer(members[f"left.{ext}"], np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    right = cv2.cvtColor(cv2.imdecode(np.frombuffer(members[f"right.{ext}"], np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    disp = decode_disparity(cv2.imdecode(np.frombuffer(members["disp.png"], np.uint8), cv2.IMREAD_UNCHANGED), meta["disp_scale"])
    flags = cv2.imdecode(np.frombuffer(members["mask.png"], np.uint8), cv2.IMREAD_UNCHANGED)
    K = np.asarray(meta["K"], dtype=np.float64)

    finite = np.isfinite(disp)
    hi = float(np.percentile(disp[finite], 99)) if finite.any() else 1.0
    disp_rgb = colorize_disparity(disp, hi)
    window = int(meta.get("normal_window_px", 28))
    teacher_n = _normals_rgb(local_plane_normals(disp, K, window_px=window))
    mono_n = _mono_normals(out_dir, meta, left, K, disp, window, (flags & MaskFlag.SKY) > 0)
    mono_rgb = _normals_rgb(mono_n) if mono_n is not None else np.full_like(left, 40)

    overlay = left.copy()
    colour = np.zeros_like(left)
    colour[:] = (128, 128, 128)
    valid = (flags & MaskFlag.TEACHER_VALID) > 0
    colour[valid] = (220, 40, 40)
    colour[(flags & MaskFlag.NORMAL_CONSISTENT) > 0] = (40, 200, 60)
    colour[(flags & MaskFlag.SKY) > 0] = (60, 110, 240)
    colour[(flags & MaskFlag.SKY_UNDECIDED) > 0] = (230, 200, 40)
    overlay = cv2.addWeighted(overlay, 0.45, colour, 0.55, 0)

    top = np.hstack([_label(left, "left"), _label(right, "right"), _label(disp_rgb, f"disparity (0-{hi:.0f} px)")])
    bottom = np.hstack([
        _label(teacher_n, "teacher normals"),
        _label(mono_rgb, "mono normals" if mono_n is not None else "mono: none"),
        _label(overlay, f"mask: consistent {meta.get('consistent_fraction') or 0:.2f}"),
    ])
    return np.vstack([top, bottom])


def write_panel(out_dir: Path, key: str, output: Path) -> Path:
    panel = render_panel(out_dir, key)
    output.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(output), cv2.cvtColor(panel, cv2.COLOR_RGB2BGR)):
        raise PanelError(f"could not write {output}")
    return output
