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

from .masks import PLANE_MEMBERS
from .writer import FRAMES_SCHEMA, TMP_SUFFIX

MEMBER_RE = re.compile(r"^(?P<key>[A-Za-z0-9-]+_[0-9]{6,})\.(?P<ext>left\.jpg|right\.jpg|left\.png|right\.png|disp\.png|mask\.png|json"
                       r"|angle\.png|planedev\.png|planeres\.png)$")
REQUIRED_KINDS = ("left", "right", "disp.png", "mask.png", "json")
PLANE_KINDS = tuple(PLANE_MEMBERS)  # required when the sample's normal check ran ("done")
# Rejections decided after the models: the frames --keep-rejected stores.
STORED_REJECT_CODES = ("mono_fit_failed", "mono_fit_implausible")


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _schema_problems(obj: object, schema_name: str, where: str) -> list[str]:
    validator = jsonschema.Draft202012Validator(schemas.load(schema_name))
    return [f"{where}: {'/'.join(map(str, e.path)) or '(root)'}: {e.message}" for e in validator.iter_errors(obj)]


def _check_tar(tar_path: Path, expected: dict[str, str | None], decode_images: bool, what: str = "kept") -> tuple[list[str], int]:
    """Problems of one sample tar. ``expected``: key -> the parquet reason
    (``None`` for kept frames) of every frame the tar must hold, no more."""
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
        if not isinstance(meta, dict):
            continue
        if meta.get("key") != key:
            problems.append(f"{name}: {key}.json names key {meta.get('key')!r}")
        if key in expected and meta.get("reason") != expected[key]:
            problems.append(f"{name}: {key}.json reason {meta.get('reason')!r} differs from the parquet's {expected[key]!r}")
        planes = [k for k in PLANE_KINDS if k in members]
        if meta.get("normal_check") == "done" and len(planes) != len(PLANE_KINDS):
            problems.append(f"{name}: sample {key} ran the normal check but lacks "
                            f"{', '.join(k for k in PLANE_KINDS if k not in members)}")
        elif meta.get("normal_check") != "done" and planes:
            problems.append(f"{name}: sample {key} has {', '.join(planes)} but its normal check is {meta.get('normal_check')!r}")
        if decode_images:
            size = (meta.get("height"), meta.get("width"))
            kinds = [("left", cv2.IMREAD_COLOR, np.uint8), ("right", cv2.IMREAD_COLOR, np.uint8),
                     ("disp.png", cv2.IMREAD_UNCHANGED, np.uint16), ("mask.png", cv2.IMREAD_UNCHANGED, np.uint8)]
            kinds += [(k, cv2.IMREAD_UNCHANGED, np.uint16) for k in planes]
            for kind, flags, dtype in kinds:
                img = cv2.imdecode(np.frombuffer(members[kind], np.uint8), flags)
                if img is None:
                    problems.append(f"{name}: {key} {kind} does not decode")
                elif img.dtype != dtype or img.shape[:2] != size:
                    problems.append(f"{name}: {key} {kind} is {img.dtype} {img.shape[1]}x{img.shape[0]}, expected {np.dtype(dtype)} {size[1]}x{size[0]}")
    keys = set(samples)
    if keys != set(expected):
        extra, lost = sorted(keys - set(expected)), sorted(set(expected) - keys)
        if extra:
            problems.append(f"{name}: samples not listed as {what} in the parquet: {', '.join(extra[:5])}")
        if lost:
            problems.append(f"{name}: {what} frames missing from the tar: {', '.join(lost[:5])}")
    return problems, len(samples)


def _check_file(path: Path, entry: dict, stats: dict, keys: tuple[str, str, str]) -> list[str]:
    """sha256 and size of a tar against its index entry and stats (``keys``: name, bytes, sha256 fields)."""
    problems = []
    _, bytes_key, sha_key = keys
    digest = _sha256(path)
    if digest != entry.get(sha_key) or digest != stats.get(sha_key):
        problems.append(f"{path.name}: sha256 {digest[:12]}… differs from the index/stats")
    if path.stat().st_size != entry.get(bytes_key):
        problems.append(f"{path.name}: {path.stat().st_size} bytes, index says {entry.get(bytes_key)}")
    return problems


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
        problems += _check_file(tar_path, entry, stats, ("tar", "bytes", "sha256"))
        rejected_path = None
        if "rejected_tar" in entry or "rejected_tar" in stats:
            if entry.get("rejected_tar") != stats.get("rejected_tar"):
                problems.append(f"{stats_path.name}: rejected tar {stats.get('rejected_tar')!r}, index says {entry.get('rejected_tar')!r}")
                continue
            rejected_path = out_dir / entry["rejected_tar"]
            listed.add(entry["rejected_tar"])
            if not rejected_path.exists():
                problems.append(f"{entry['rejected_tar']}: missing (listed in index.json)")
                continue
            problems += _check_file(rejected_path, entry, stats, ("rejected_tar", "rejected_bytes", "rejected_sha256"))
        try:
            table = pq.read_table(pq_path)
        except Exception as exc:  # noqa: BLE001 - any parquet failure is a bad file, reported by name
            problems.append(f"{pq_path.name}: unreadable parquet ({exc})")
            continue
        if not table.schema.equals(FRAMES_SCHEMA, check_metadata=False):
            problems.append(f"{pq_path.name}: columns differ from schemas/frames.columns.json")
            continue
        rows = table.select(["key", "status", "reason", "reason_code", "valid_fraction"]).to_pylist()
        kept = {r["key"]: None for r in rows if r["status"] == "kept"}
        if len(rows) != entry.get("frames_total"):
            problems.append(f"{pq_path.name}: {len(rows)} rows, index says {entry.get('frames_total')}")
        if len(kept) != entry.get("samples"):
            problems.append(f"{pq_path.name}: {len(kept)} kept rows, index says {entry.get('samples')} samples")
        tar_problems, n = _check_tar(tar_path, kept, decode_images)
        problems += tar_problems
        samples_checked += n
        if rejected_path is not None:
            # Rejected after the models: the frame reached the masks, or its mono fit was rejected.
            stored = {r["key"]: r["reason"] for r in rows if r["status"] == "rejected"
                      and (r["valid_fraction"] is not None or r["reason_code"] in STORED_REJECT_CODES)}
            if len(stored) != entry.get("rejected_samples"):
                problems.append(f"{pq_path.name}: {len(stored)} rows rejected after the models, index says "
                                f"{entry.get('rejected_samples')} rejected samples")
            tar_problems, n = _check_tar(rejected_path, stored, decode_images, "rejected after the models")
            problems += tar_problems
            samples_checked += n
    for p in sorted(out_dir.iterdir()):
        if p.name.endswith(TMP_SUFFIX):
            problems.append(f"{p.name}: stray temporary file")
        elif p.name.startswith(("shard-", "rejected-")) and p.name not in listed:
            problems.append(f"{p.name}: not listed in index.json")
    return {"ok": not problems, "problems": problems, "shards_checked": len(shards), "samples_checked": samples_checked}
