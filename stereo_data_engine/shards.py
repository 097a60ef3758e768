"""Reading curated shards back: the exact decode of each member.

webdataset's built-in image decoders turn a 16-bit PNG into 8 bits, which
would destroy ``disp.png``; :func:`decode_sample` decodes every member itself
with OpenCV (``IMREAD_UNCHANGED``) and is what both the demo and the trainer's
loader use. Nothing here unpickles: members are images and JSON only.
"""

from __future__ import annotations

import json
from typing import Iterable, Iterator

import cv2
import numpy as np

from .conventions import MaskFlag, decode_disparity


class SampleDecodeError(ValueError):
    pass


def _image(data: bytes, key: str, name: str, flags: int) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if img is None:
        raise SampleDecodeError(f"{key}: {name} does not decode")
    return img


def sky_disparity_px(meta: dict) -> float | None:
    """The sample's sky label, px in the stored pair, or ``None`` when unknown.

    Raises:
        SampleDecodeError: a value that is not a finite number ``>= 0``.
    """
    value = meta.get("sky_disparity_px")
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (np.isfinite(value) and value >= 0):
        raise SampleDecodeError(f"{meta.get('key', '?')}: sky_disparity_px must be a number >= 0 or null, got {value!r}")
    return float(value)


def decode_sample(raw: dict) -> dict:
    """Raw webdataset sample (member extension → bytes, plus ``__key__``) →

    - ``left``, ``right``: uint8 (H, W, 3) RGB
    - ``disparity``: float32 (H, W), NaN where there is no label; at sky
      (bit 4) the stored pair's infinity disparity ``meta["sky_disparity_px"]``
      when it is known (calibrated or parallel footage), else NaN (sky
      flagged, not supervised; also for metadata without the key, written
      before it existed, whose rig is unknown)
    - ``flags``: uint8 (H, W) :class:`MaskFlag` bits (16: sky-undecided,
      never labelled)
    - ``meta``: the sample's JSON metadata
    """
    key = raw.get("__key__", "?")
    if "json" not in raw or "disp.png" not in raw or "mask.png" not in raw:
        raise SampleDecodeError(f"{key}: missing members (have {sorted(k for k in raw if not k.startswith('__'))})")
    meta = json.loads(raw["json"])
    ext = "png" if "left.png" in raw else "jpg"
    left = cv2.cvtColor(_image(raw[f"left.{ext}"], key, f"left.{ext}", cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    right = cv2.cvtColor(_image(raw[f"right.{ext}"], key, f"right.{ext}", cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    code = _image(raw["disp.png"], key, "disp.png", cv2.IMREAD_UNCHANGED)
    flags = _image(raw["mask.png"], key, "mask.png", cv2.IMREAD_UNCHANGED)
    if code.dtype != np.uint16:
        raise SampleDecodeError(f"{key}: disp.png is {code.dtype}, expected 16-bit")
    disparity = decode_disparity(code, meta["disp_scale"])
    sky_value = sky_disparity_px(meta)
    disparity[(flags & MaskFlag.SKY) > 0] = np.nan if sky_value is None else np.float32(sky_value)
    disparity[(flags & MaskFlag.SKY_UNDECIDED) > 0] = np.nan
    return {"key": key, "left": left, "right": right, "disparity": disparity, "flags": flags, "meta": meta}


def iter_samples(urls: str | Iterable[str]) -> Iterator[dict]:
    """Decoded samples of the given shards in order (webdataset, no shuffling)."""
    import webdataset as wds

    dataset = wds.WebDataset(urls, shardshuffle=False, empty_check=False)
    for raw in dataset:
        yield decode_sample(raw)
