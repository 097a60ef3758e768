"""Reading and writing per-pixel maps (disparity, depth, inverse depth, masks).

Formats, exactly as their writers define them:

- **PFM** (``.pfm``): a text header of three whitespace-separated lines --
  ``Pf`` (1 channel) or ``PF`` (3 channels), ``<width> <height>``, and a
  scale whose *sign* gives the byte order of the float32 samples (negative =
  little-endian, positive = big-endian; its magnitude is not used). Exactly
  one whitespace byte separates the scale from the samples. Rows are stored
  **bottom-to-top**. ``inf`` and ``NaN`` mean "unknown".
- **16-bit PNG** (``.png``): ``value = code / scale``, code 0 = unknown. The
  KITTI disparity format is the special case ``scale = 256``.
- **NPY** (``.npy``): a plain numeric array. Never loaded with
  ``allow_pickle``: an object array or pickled file is refused.

In memory every map follows :mod:`stereo_data_engine.conventions`: float32
``(H, W)`` with ``NaN`` for unknown; masks are bool ``(H, W)``.

Every read error is a :class:`MapFormatError` whose message starts with the
file name, so it can be recorded as a frame's error reason as is.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

# The order in which :func:`find_map` tries extensions for one name: NPY is
# exact and fastest to load, PFM is exact float32, PNG is quantised.
MAP_EXTENSIONS: tuple[str, ...] = (".npy", ".pfm", ".png")
# Sky masks: no float formats.
MASK_EXTENSIONS: tuple[str, ...] = (".npy", ".png")

KITTI_DISP_SCALE = 256.0

_PFM_MAGIC = {b"Pf": 1, b"PF": 3}
_WHITESPACE = b" \t\r\n"


class MapFormatError(ValueError):
    """A map file is missing, truncated or not in the expected format. The
    message names the file."""


# ---------------------------------------------------------------------------
# PFM


def read_pfm(path: str | os.PathLike) -> np.ndarray:
    """Read a PFM file.

    Returns float32 ``(H, W)`` for ``Pf`` or ``(H, W, 3)`` for ``PF``, rows
    top-to-bottom (the on-disk bottom-to-top order is undone), native byte
    order. Values are returned as stored: ``inf``/``NaN`` are *not* replaced
    here (:func:`read_map` does that).

    Raises :class:`MapFormatError` for a missing file, a bad header, or a
    sample block shorter or longer than ``width * height * channels * 4``.
    """
    path = Path(path)
    data = _read_bytes(path)

    # Tokenise the header by hand: some writers separate the fields with
    # spaces rather than newlines, and the sample block starts right after the
    # single whitespace byte that ends the scale.
    pos = 0
    tokens: list[bytes] = []
    while len(tokens) < 4:
        while pos < len(data) and data[pos] in _WHITESPACE:
            pos += 1
        start = pos
        while pos < len(data) and data[pos] not in _WHITESPACE:
            pos += 1
        if start == pos or pos - start > 32:
            raise MapFormatError(f"{path}: not a PFM file (incomplete or malformed header)")
        tokens.append(data[start:pos])
        if len(tokens) == 1 and tokens[0] not in _PFM_MAGIC:
            raise MapFormatError(f"{path}: not a PFM file (magic {tokens[0][:8]!r}, expected b'Pf' or b'PF')")
    if pos >= len(data):
        raise MapFormatError(f"{path}: truncated PFM (header without samples)")
    pos += 1  # the one whitespace byte after the scale

    channels = _PFM_MAGIC[tokens[0]]
    try:
        width, height = int(tokens[1]), int(tokens[2])
        scale = float(tokens[3])
    except ValueError:
        raise MapFormatError(f"{path}: malformed PFM header {b' '.join(tokens)!r}") from None
    if width <= 0 or height <= 0:
        raise MapFormatError(f"{path}: PFM size must be positive, got {width}x{height}")
    if scale == 0.0 or not np.isfinite(scale):
        raise MapFormatError(f"{path}: PFM scale must be a non-zero number (its sign is the byte order), got {scale}")

    expected = width * height * channels * 4
    got = len(data) - pos
    # A Windows-style "\r\n" after the scale: one byte too many, and it is "\n".
    if got == expected + 1 and data[pos - 1 : pos + 1] == b"\r\n":
        pos, got = pos + 1, got - 1
    if got < expected:
        raise MapFormatError(
            f"{path}: truncated PFM: {width}x{height}x{channels} float32 needs {expected} bytes, found {got}"
        )
    if got > expected:
        raise MapFormatError(
            f"{path}: PFM has {got - expected} unexpected trailing bytes after the "
            f"{width}x{height}x{channels} samples (wrong size in the header?)"
        )
    dtype = np.dtype("<f4") if scale < 0 else np.dtype(">f4")
    samples = np.frombuffer(data, dtype=dtype, count=width * height * channels, offset=pos)
    shape = (height, width) if channels == 1 else (height, width, 3)
    # flipud: the file stores the bottom row first.
    return np.ascontiguousarray(samples.reshape(shape)[::-1], dtype=np.float32)


def write_pfm(path: str | os.PathLike, array: np.ndarray, *, little_endian: bool = True) -> None:
    """Write ``array`` (``(H, W)`` -> ``Pf``, ``(H, W, 3)`` -> ``PF``) as PFM.

    Samples are written as float32 (``NaN``/``inf`` kept, they mean unknown),
    bottom row first, with scale ``-1.0`` (little-endian) or ``1.0``
    (big-endian).
    """
    a = np.asarray(array)
    if a.ndim == 2:
        magic = b"Pf"
    elif a.ndim == 3 and a.shape[2] == 3:
        magic = b"PF"
    else:
        raise ValueError(f"{path}: PFM holds (H, W) or (H, W, 3), got shape {a.shape}")
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise ValueError(f"{path}: PFM holds numbers, got dtype {a.dtype}")
    if a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"{path}: cannot write an empty map of shape {a.shape}")
    height, width = a.shape[:2]
    dtype = "<f4" if little_endian else ">f4"
    header = b"%s\n%d %d\n%s\n" % (magic, width, height, b"-1.0" if little_endian else b"1.0")
    body = np.ascontiguousarray(a[::-1], dtype=dtype).tobytes()
    _write_bytes(Path(path), header + body)


# ---------------------------------------------------------------------------
# 16-bit PNG


def read_png16(path: str | os.PathLike, scale: float = KITTI_DISP_SCALE) -> np.ndarray:
    """Read a single-channel 16-bit PNG as float32 ``(H, W)``:
    ``code / scale``, code 0 -> ``NaN``.

    Raises :class:`MapFormatError` for a missing or undecodable file, an 8-bit
    PNG (a visualisation, not a fixed-point map) or a multi-channel PNG.
    """
    if not scale > 0:
        raise ValueError(f"{path}: PNG scale must be > 0, got {scale}")
    path = Path(path)
    code = _decode_png(path)
    if code.dtype != np.uint16:
        bits = 8 * code.dtype.itemsize
        raise MapFormatError(
            f"{path}: expected a 16-bit PNG map, got a {bits}-bit PNG ({code.dtype}); "
            "8-bit PNGs are visualisations and cannot hold disparity or depth"
        )
    if code.ndim != 2:
        raise MapFormatError(f"{path}: expected a single-channel 16-bit PNG, got {code.shape[2]} channels")
    values = code.astype(np.float32) / np.float32(scale)
    values[code == 0] = np.nan
    return values


def write_png16(path: str | os.PathLike, values: np.ndarray, scale: float = KITTI_DISP_SCALE) -> None:
    """Write float ``(H, W)`` as a 16-bit PNG with ``code = rint(value * scale)``.

    Unknown (``NaN``, ``inf``) -> code 0. Values must lie in
    ``[0, 65535 / scale]``; a value out of range raises ``ValueError`` rather
    than being silently clipped. Positive values below ``0.5 / scale`` round
    to code 0 and so read back as unknown.
    """
    if not scale > 0:
        raise ValueError(f"{path}: PNG scale must be > 0, got {scale}")
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 2:
        raise ValueError(f"{path}: a 16-bit PNG map must be (H, W), got shape {v.shape}")
    finite = np.isfinite(v)
    code = np.zeros(v.shape, dtype=np.float64)
    code[finite] = np.rint(v[finite] * scale)
    if finite.any():
        lo, hi = code[finite].min(), code[finite].max()
        if lo < 0 or hi > 65535:
            raise ValueError(
                f"{path}: values must lie in [0, {65535 / scale:g}] for scale {scale:g}, "
                f"got [{v[finite].min():g}, {v[finite].max():g}]"
            )
    _encode_png(Path(path), code.astype(np.uint16))


def read_kitti_disparity(path: str | os.PathLike) -> np.ndarray:
    """KITTI disparity PNG: ``uint16 / 256``, 0 = unknown -> float32 ``(H, W)``."""
    return read_png16(path, KITTI_DISP_SCALE)


def write_kitti_disparity(path: str | os.PathLike, disparity: np.ndarray) -> None:
    """Inverse of :func:`read_kitti_disparity` (at most 255.99 px)."""
    write_png16(path, disparity, KITTI_DISP_SCALE)


# ---------------------------------------------------------------------------
# NPY


def read_npy(path: str | os.PathLike) -> np.ndarray:
    """Load a ``.npy`` array without ever unpickling.

    Raises :class:`MapFormatError` for a missing file, a pickled/object
    array, an ``.npz`` archive, or a file that is not NPY at all.
    """
    path = Path(path)
    if not path.is_file():
        raise MapFormatError(f"{path}: no such file")
    try:
        arr = np.load(path, allow_pickle=False)
    except ValueError as e:  # numpy's message for object arrays / pickles
        if "pickle" in str(e).lower():
            raise MapFormatError(f"{path}: holds a pickled/object array; maps must be plain numeric .npy") from None
        raise MapFormatError(f"{path}: not a readable .npy file ({e})") from None
    except (OSError, EOFError) as e:
        raise MapFormatError(f"{path}: not a readable .npy file ({e})") from None
    if not isinstance(arr, np.ndarray):  # np.load returns an NpzFile for .npz archives
        if hasattr(arr, "close"):
            arr.close()
        raise MapFormatError(f"{path}: is an .npz archive, expected a single .npy array")
    return arr


# ---------------------------------------------------------------------------
# Generic readers


def read_map(path: str | os.PathLike, *, png_scale: float = KITTI_DISP_SCALE) -> np.ndarray:
    """Read a per-pixel map by extension (``.pfm``, ``.png``, ``.npy``).

    Returns float32 ``(H, W)``, C-contiguous, with unknown -> ``NaN``: PFM and
    NPY non-finite values (``inf``, ``NaN``), PNG code 0. A singleton channel
    axis (``(H, W, 1)`` or ``(1, H, W)``, as some tools save it) is dropped.
    PNG values are ``code / png_scale``.

    Raises :class:`MapFormatError` naming the file for: a missing file, an
    unknown extension, a truncated PFM, an 8-bit PNG, a map that is not
    single-channel 2-D, a non-numeric (bool, complex, object, pickled) NPY.
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".pfm":
        m = read_pfm(path)
    elif ext == ".png":
        return read_png16(path, png_scale)  # already float32 (H, W), 0 -> NaN
    elif ext == ".npy":
        m = read_npy(path)
        if m.dtype.kind not in "fiu":  # float, signed, unsigned
            raise MapFormatError(f"{path}: a map must hold real numbers, got dtype {m.dtype}")
    else:
        raise MapFormatError(f"{path}: unknown map extension {path.suffix!r} (expected .pfm, .png or .npy)")

    if m.ndim == 3 and m.shape[2] == 1:
        m = m[:, :, 0]
    elif m.ndim == 3 and m.shape[0] == 1:
        m = m[0]
    if m.ndim != 2:
        raise MapFormatError(f"{path}: expected a single-channel (H, W) map, got shape {m.shape}")
    if m.shape[0] == 0 or m.shape[1] == 0:
        raise MapFormatError(f"{path}: empty map of shape {m.shape}")
    out = np.array(m, dtype=np.float32, order="C")  # always a private, writable copy
    out[~np.isfinite(out)] = np.nan
    return out


def read_mask(path: str | os.PathLike) -> np.ndarray:
    """Read a binary mask (e.g. sky) as bool ``(H, W)``; nonzero = True.

    ``.png``: 8- or 16-bit, grayscale, or colour (True where any colour
    channel is nonzero; an alpha channel is ignored). ``.npy``: a bool or
    integer ``(H, W)`` array.
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".png":
        img = _decode_png(path)
        if img.ndim == 3:
            img = img[:, :, :3].max(axis=2)
        return img != 0
    if ext == ".npy":
        m = read_npy(path)
        if m.dtype.kind not in "biu":
            raise MapFormatError(f"{path}: a mask must be bool or integer, got dtype {m.dtype}")
        if m.ndim == 3 and m.shape[2] == 1:
            m = m[:, :, 0]
        if m.ndim != 2:
            raise MapFormatError(f"{path}: expected an (H, W) mask, got shape {m.shape}")
        return np.ascontiguousarray(m != 0)
    raise MapFormatError(f"{path}: unknown mask extension {path.suffix!r} (expected .png or .npy)")


def find_map(
    directory: str | os.PathLike, names: Sequence[str], *, extensions: Sequence[str] = MAP_EXTENSIONS
) -> Path | None:
    """The first existing ``directory/<name><ext>``, trying each name in order
    and, for each name, the extensions in order (``.npy``, ``.pfm``,
    ``.png`` by default). ``None`` if there is none.

    Names are plain file names: one containing a path separator or equal to
    ``.``/``..`` raises ``ValueError`` (it could reach outside ``directory``).
    """
    directory = Path(directory)
    for name in names:
        if not name or name in (".", "..") or "/" in name or "\\" in name or os.sep in name:
            raise ValueError(f"map name must be a plain file name, got {name!r}")
        for ext in extensions:
            candidate = directory / f"{name}{ext}"
            if candidate.is_file():
                return candidate
    return None


# ---------------------------------------------------------------------------
# helpers


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise MapFormatError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise MapFormatError(f"{path}: is a directory, not a map file") from None


def _write_bytes(path: Path, data: bytes) -> None:
    # Write then rename, so a crash never leaves a truncated map behind.
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _decode_png(path: Path) -> np.ndarray:
    # imdecode on bytes rather than imread on the path: it separates "missing"
    # from "corrupt" and handles non-ASCII paths.
    data = _read_bytes(path)
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise MapFormatError(f"{path}: not a decodable PNG (truncated or corrupt?)")
    return img


def _encode_png(path: Path, code: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", code)
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    _write_bytes(path, buf.tobytes())


__all__ = [
    "MAP_EXTENSIONS",
    "MASK_EXTENSIONS",
    "KITTI_DISP_SCALE",
    "MapFormatError",
    "find_map",
    "read_kitti_disparity",
    "read_map",
    "read_mask",
    "read_npy",
    "read_pfm",
    "read_png16",
    "write_kitti_disparity",
    "write_pfm",
    "write_png16",
]
