"""``sde validate``: check an output folder against ``schemas/`` and its index.

Tars are read member by member with :mod:`tarfile` (nothing is extracted,
nothing is unpickled); member names are checked before anything else is
done with them.
"""

from __future__ import annotations

import hashlib
import json
import re
import tarfile
from collections import defaultdict
from pathlib import Path

import cv2
import jsonschema
import numpy as np
import pyarrow.parquet as pq

import schemas

from .writer import FRAMES_SCHEMA, TMP_SUFFIX

MEMBER_RE = re.compile(r"^(?P<key>[A-Za-z0-9-]+_[0-9]{6,})\.(?P<ext>left\.jpg|right\.jpg|left\.png|right\.png|disp\.png|mask\.png|json)$")
REQUIRED_KINDS = ("left", "right", "disp.png", "mask.png", "json")


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _schema_problems(obj: object, schema_name: str, where: str) -> list[str]:
    validator = jsonschema.Draft202012Validator(schemas.load(schema_name))
    return [f"{where}: {'/'.join(map(str, e.path)) or '(root)'}: {e.message}" for e in validator.iter_errors(obj)]


def _check_tar(tar_path: Path, kept_keys: set[str], decode_images: bool) -> tuple[list[str], int]:
    problems: list[str] = []
    name = tar_path.name
    samples: dict[str, dict[str, bytes]] = defaultdict(dict)
    try:
        with tarfile.open(tar_path, "r:") as tf:
            for member in tf:
                if not member.isfile():
                    problems.append(f"{name}: member {member.name!r} is not a regular file")
                    continue
                m = MEMBER_RE.match(member.name)
                if m is None:
                    problems.append(f"{name}: unexpected member name {member.name!r}")
                    continue
                kind = m["ext"].split(".")[0] if m["ext"].startswith(("left", "right")) else m["ext"]
                data = tf.extractfile(member).read()  # type: ignore[union-attr]
                samples[m["key"]][kind] = data
    except (tarfile.TarError, OSError, EOFError) as exc:
        return [f"{name}: unreadable tar ({exc})"], 0
    for key, members in samples.items():
        missing = [k for k in REQUIRED_KINDS if k not in members]
        if missing:
            problems.append(f"{name}: sample {key} lacks {', '.join(missing)}")
            continue
        try:
            meta = json.loads(members["json"])
        except ValueError as exc:
            problems.append(f"{name}: {key}.json is not JSON ({exc})")
            continue
        problems += _schema_problems(meta, "sample.schema.json", f"{name}: {key}.json")
        if isinstance(meta, dict) and meta.get("key") != key:
            problems.append(f"{name}: {key}.json names key {meta.get('key')!r}")
        if decode_images and isinstance(meta, dict):
            size = (meta.get("height"), meta.get("width"))
            for kind, flags, dtype in (("left", cv2.IMREAD_COLOR, np.uint8), ("right", cv2.IMREAD_COLOR, np.uint8),
                                       ("disp.png", cv2.IMREAD_UNCHANGED, np.uint16), ("mask.png", cv2.IMREAD_UNCHANGED, np.uint8)):
                img = cv2.imdecode(np.frombuffer(members[kind], np.uint8), flags)
                if img is None:
                    problems.append(f"{name}: {key} {kind} does not decode")
                elif img.dtype != dtype or img.shape[:2] != size:
                    problems.append(f"{name}: {key} {kind} is {img.dtype} {img.shape[1]}x{img.shape[0]}, expected {np.dtype(dtype)} {size[1]}x{size[0]}")
    keys = set(samples)
    if keys != kept_keys:
        extra, lost = sorted(keys - kept_keys), sorted(kept_keys - keys)
        if extra:
            problems.append(f"{name}: samples not listed as kept in the parquet: {', '.join(extra[:5])}")
        if lost:
            problems.append(f"{name}: kept frames missing from the tar: {', '.join(lost[:5])}")
    return problems, len(samples)


def validate_output(out_dir: Path, *, decode_images: bool = True) -> dict:
    """Returns ``{"ok", "problems": [str], "shards_checked", "samples_checked"}``;
    every problem names its file."""
    out_dir = Path(out_dir)
    problems: list[str] = []
    index_path = out_dir / "index.json"
    if not index_path.exists():
        return {"ok": False, "problems": [f"{out_dir}: no index.json (run unfinished, or not a curation output)"],
                "shards_checked": 0, "samples_checked": 0}
    try:
        index = json.loads(index_path.read_text(encoding="utf-8"))
    except ValueError as exc:
        return {"ok": False, "problems": [f"index.json: not JSON ({exc})"], "shards_checked": 0, "samples_checked": 0}
    problems += _schema_problems(index, "index.schema.json", "index.json")
    shards = index.get("shards", []) if isinstance(index, dict) else []
    listed = set()
    samples_checked = 0
    for entry in shards:
        if not isinstance(entry, dict) or not all(k in entry for k in ("tar", "frames", "stats")):
            continue
        listed.update((entry["tar"], entry["frames"], entry["stats"]))
        tar_path, pq_path, stats_path = out_dir / entry["tar"], out_dir / entry["frames"], out_dir / entry["stats"]
        missing = [p.name for p in (tar_path, pq_path, stats_path) if not p.exists()]
        if missing:
            problems.append(f"{entry['tar']}: missing file(s) {', '.join(missing)}")
            continue
        stats = json.loads(stats_path.read_text(encoding="utf-8"))
        problems += _schema_problems(stats, "shard_stats.schema.json", stats_path.name)
        digest = _sha256(tar_path)
        if digest != entry.get("sha256") or digest != stats.get("sha256"):
            problems.append(f"{tar_path.name}: sha256 {digest[:12]}… differs from the index/stats")
        if tar_path.stat().st_size != entry.get("bytes"):
            problems.append(f"{tar_path.name}: {tar_path.stat().st_size} bytes, index says {entry.get('bytes')}")
        try:
            table = pq.read_table(pq_path)
        except Exception as exc:  # noqa: BLE001 - any parquet failure is a bad file, reported by name
            problems.append(f"{pq_path.name}: unreadable parquet ({exc})")
            continue
        if not table.schema.equals(FRAMES_SCHEMA, check_metadata=False):
            problems.append(f"{pq_path.name}: columns differ from schemas/frames.columns.json")
            continue
        status = table.column("status").to_pylist()
        kept_keys = {k for k, s in zip(table.column("key").to_pylist(), status) if s == "kept"}
        if len(status) != entry.get("frames_total"):
            problems.append(f"{pq_path.name}: {len(status)} rows, index says {entry.get('frames_total')}")
        if len(kept_keys) != entry.get("samples"):
            problems.append(f"{pq_path.name}: {len(kept_keys)} kept rows, index says {entry.get('samples')} samples")
        tar_problems, n = _check_tar(tar_path, kept_keys, decode_images)
        problems += tar_problems
        samples_checked += n
    for p in sorted(out_dir.iterdir()):
        if p.name.endswith(TMP_SUFFIX):
            problems.append(f"{p.name}: stray temporary file")
        elif p.name.startswith("shard-") and p.name not in listed:
            problems.append(f"{p.name}: not listed in index.json")
    return {"ok": not problems, "problems": problems, "shards_checked": len(shards), "samples_checked": samples_checked}
