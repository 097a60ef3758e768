"""Validation split by source or shot, weighted mixing of shard sets, and the leakage guard
(training on a benchmark's pairs is said loudly and recorded; `sde eval` refuses to call it zero-shot)."""

from __future__ import annotations

import json
from collections import Counter
from itertools import islice
from pathlib import Path

import cv2
import numpy as np
import pytest

from stereo_data_engine.mapio import write_pfm
from stereo_data_engine.output.writer import ShardWriter
from train.distill import DistillConfig, train, training_stream
from train.evaluate import SeenPairsError, evaluate
from train.holdout import plan_holdout
from train.leakage import RECORD_FILE, leakage_warnings, read_record, training_record
from train.loader import AugmentConfig, CuratedShards
from train.shard_index import frames_of, shard_frames
from train_shards import curated_sample, plane_samples, shifted_pair, write_shards

FULL = AugmentConfig.off(crop=None)


def _keys(stream, n=10_000) -> list[str]:
    """Every key of one epoch of a single-reader stream."""
    out = []
    for sample, (epoch, _) in islice(stream.reader_samples(_reader(), (0, 0)), n):
        if epoch > 0:
            break
        out.append(sample["key"])
    return out


def _reader():
    from train.loader import Reader

    return Reader(0, 1, 0, 1)


def _sourced(sources: dict[str, int], h=24, w=32) -> list:
    """Samples of several sources (``{name: frames}``), each a textured pair at 3 px."""
    out = []
    for s, (name, n) in enumerate(sources.items()):
        for i in range(n):
            left, right, label = shifted_pair(h, w, 3, seed=100 * s + i)
            flags = np.where(np.isfinite(label), 1 | 2 | 8, 0).astype(np.uint8)
            out.append(curated_sample(name, i, left, right, label, flags))
    return out


def _write(out: Path, samples: list, per_shard: int, shots: dict[str, int] | None = None) -> None:
    """Shards with their frames tables filled (as curation writes them); ``shots``: frames per shot."""
    out.mkdir(parents=True, exist_ok=True)
    for shard_id, start in enumerate(range(0, len(samples), per_shard)):
        with ShardWriter(out, shard_id) as writer:
            for sample in samples[start:start + per_shard]:
                tar = writer.add_sample(sample)
                per = (shots or {}).get(sample.metadata["source"])
                writer.add_row({"key": sample.key, "source": sample.metadata["source"], "status": "kept",
                                "sample_tar": tar, "frame_index": sample.metadata["frame_index"],
                                "shot": None if per is None else sample.metadata["frame_index"] // per})
            writer.finish({})


# --- the frames of shards -------------------------------------------------------------


def test_frames_are_read_from_the_table_and_from_the_tar_when_it_has_none(tmp_path):
    samples = _sourced({"a": 3, "b": 2})
    _write(tmp_path / "table", samples, 5, shots={"/data/a.mp4": 2})
    write_shards(tmp_path / "bare", samples, per_shard=5)  # no rows in its frames table
    with_table = shard_frames(str(tmp_path / "table" / "shard-000000.tar"))
    from_tar = shard_frames(str(tmp_path / "bare" / "shard-000000.tar"))
    assert [(r.key, r.source) for r in with_table] == [(s.key, s.metadata["source"]) for s in samples]
    assert sorted((r.key, r.source) for r in from_tar) == sorted((r.key, r.source) for r in with_table)
    assert [r.shot for r in with_table] == [0, 0, 1, None, None]  # a source without shots: None


# --- the split ------------------------------------------------------------------------


def test_split_by_source_holds_out_whole_sources_never_trained_on(tmp_path):
    sources = {f"video{i}": 3 for i in range(10)}
    _write(tmp_path, _sourced(sources), per_shard=4)  # shards cut across sources, as curation's are
    urls = sorted(str(p) for p in tmp_path.glob("shard-*.tar"))
    holdout = plan_holdout(urls, "source", 0.2, seed=0)
    assert holdout.units_total == 10 and holdout.units_held_out == 2
    train_keys = _keys(CuratedShards(urls, augment=FULL, shuffle_buffer=0, holdout=holdout))
    val_keys = _keys(CuratedShards(urls, augment=FULL, shuffle_buffer=0, holdout=holdout, held_out=True))
    source_of = {r.key: r.source for refs in frames_of(urls).values() for r in refs}
    assert len(val_keys) == 6 and len(train_keys) == 24  # every frame on exactly one side
    assert not set(train_keys) & set(val_keys)
    assert not {source_of[k] for k in train_keys} & {source_of[k] for k in val_keys}
    # Deterministic, and another seed holds out other sources.
    assert plan_holdout(urls, "source", 0.2, seed=0).keys == holdout.keys
    assert any(plan_holdout(urls, "source", 0.2, seed=s).keys != holdout.keys for s in (1, 2, 3))


def test_split_by_shot_keeps_each_shot_on_one_side(tmp_path):
    _write(tmp_path, _sourced({"a": 8, "b": 8}), per_shard=16, shots={"/data/a.mp4": 2, "/data/b.mp4": 4})
    urls = [str(tmp_path / "shard-000000.tar")]
    holdout = plan_holdout(urls, "shot", 0.3)
    refs = frames_of(urls)[urls[0]]
    held = {(r.source, r.shot) for r in refs if r.key in holdout.keys}
    assert holdout.units_total == 6 and len(held) == 2
    for r in refs:  # a shot is held out whole or not at all
        assert (r.key in holdout.keys) == ((r.source, r.shot) in held)


def test_a_split_of_one_source_is_refused_with_the_way_out(tmp_path):
    _write(tmp_path, _sourced({"only": 4}), per_shard=2)
    with pytest.raises(ValueError, match=r"--val-split source: the shards hold 1 source.*--val-shards"):
        plan_holdout(sorted(str(p) for p in tmp_path.glob("*.tar")), "source")
    with pytest.raises(ValueError, match="val_split"):
        DistillConfig(shards="x", out="y", val_split="frames")
    with pytest.raises(ValueError, match="not both"):
        DistillConfig(shards="x", out="y", val_split="source", val_shards="z")


# --- mixing shard sets by weight ------------------------------------------------------


def test_imported_shards_mix_in_by_weight(tmp_path):
    imported = _sourced({"imp": 8})
    _write(tmp_path / "curated", _sourced({"cur": 8}), per_shard=4)
    _write(tmp_path / "imported", imported, per_shard=4)
    cfg = DistillConfig(shards=str(tmp_path / "curated"), out=str(tmp_path / "run"),
                        mix=((str(tmp_path / "imported"), 0.3),), crop=(24, 32), spatial=False, augment=False,
                        shuffle_buffer=0)
    stream, parts = training_stream(cfg)
    assert [len(p.urls) for p in parts] == [2, 2]
    imported_keys = {s.key for s in imported}
    drawn = Counter(s["key"] in imported_keys for s, _ in islice(stream.reader_samples(_reader(), (0,) * 5), 600))
    assert 0.24 < drawn[True] / 600 < 0.36, drawn  # 0.3 +- 3 sigma of 600 draws
    with pytest.raises(ValueError, match="mix weights"):
        DistillConfig(shards="x", out="y", mix=(("a", 0.6), ("b", 0.5)))


def test_parse_mix_names_the_expected_form():
    from cli.train_cmd import parse_mix

    assert parse_mix(["s3://b/fsd/shard-{000000..000009}.tar=0.25"]) == (("s3://b/fsd/shard-{000000..000009}.tar", 0.25),)
    for bad in ("/data/fsd", "/data/fsd=heavy", "=0.3"):
        with pytest.raises(ValueError, match="SHARDS=WEIGHT"):
            parse_mix([bad])


# --- the leakage guard ----------------------------------------------------------------


def _benchmark_scene(root: Path, name: str, seed: int, h=32, w=48, d=4) -> None:
    """A Middlebury / ETH3D scene folder: im0.png, im1.png, disp0GT.pfm, mask0nocc.png."""
    left, right, label = shifted_pair(h, w, d, seed=seed)
    scene = root / name
    scene.mkdir(parents=True)
    cv2.imwrite(str(scene / "im0.png"), left[..., ::-1])
    cv2.imwrite(str(scene / "im1.png"), right[..., ::-1])
    write_pfm(scene / "disp0GT.pfm", np.nan_to_num(label, nan=np.inf))
    cv2.imwrite(str(scene / "mask0nocc.png"), np.where(np.isfinite(label), 255, 0).astype(np.uint8))


def _benchmark_sample(family: str, name: str, seed: int):
    left, right, label = shifted_pair(32, 48, 4, seed=seed)
    flags = np.where(np.isfinite(label), 1, 0).astype(np.uint8)
    sample = curated_sample(name, 0, left, right, label, flags, normal_check="skipped")
    sample.metadata["source"] = f"{family}/{name}"  # as `sde import` names it
    return sample


def test_training_on_benchmark_pairs_is_said_recorded_and_refused_by_eval(tmp_path, one_torch_thread):
    shards = tmp_path / "shards"
    samples = plane_samples(4, 32, 48, 4) + [_benchmark_sample("middlebury", "Seen", 1)]
    write_shards(shards, samples, per_shard=1)
    lines: list[str] = []
    cfg = DistillConfig(shards=str(shards), out=str(tmp_path / "run"), student="tiny", steps=1, batch_size=1,
                        crop=(32, 48), num_workers=0, shuffle_buffer=0, warmup_steps=0, log_every=1, ckpt_every=1,
                        device="cpu")
    summary = train(cfg, log=lines.append)
    assert any("1 middlebury pair(s) (Seen)" in line and "NOT zero-shot" in line for line in lines), lines
    assert summary["warnings"] == lines
    record = read_record(summary["student"])
    assert record["benchmark_pairs"] == {"middlebury": ["Seen"]} and record["frames"] == 5
    assert json.loads((tmp_path / "run" / RECORD_FILE).read_text()) == record

    bench = tmp_path / "MiddEval3" / "trainingQ"
    _benchmark_scene(bench, "Seen", 1)
    _benchmark_scene(bench, "Unseen", 2)
    _benchmark_scene(tmp_path / "eth3d", "Seen", 1)  # the same name in another benchmark
    spec = f"middlebury-Q:{bench}"
    with pytest.raises(SeenPairsError, match=r"trained on 1 of the 2 middlebury-Q pairs.*Seen.*--allow-seen"):
        evaluate(summary["student"], spec, device="cpu")
    scored = evaluate(summary["student"], spec, device="cpu", allow_seen=True)
    assert scored.summary[summary["student"]]["seen_in_training"] == 1
    clean = evaluate(summary["student"], f"eth3d:{tmp_path / 'eth3d'}", device="cpu")  # another benchmark: zero-shot
    assert clean.summary[summary["student"]]["seen_in_training"] == 0
    # The record travels into the ONNX export.
    from train.export import export_onnx

    onnx_file = tmp_path / "student.onnx"
    export_onnx(summary["student"], onnx_file, iters=1, check=False)
    with pytest.raises(SeenPairsError, match="trained on 1 of the 2"):
        evaluate(str(onnx_file), spec, device="cpu")
    # A fine-tune from it inherits the record: still refused.
    plain = tmp_path / "plain"
    write_shards(plain, plane_samples(2, 32, 48, 4), per_shard=1)
    tuned = train(DistillConfig(**{**cfg.to_dict(), "shards": str(plain), "out": str(tmp_path / "tuned"),
                                   "init": summary["student"], "student": "default"}))
    assert tuned["warnings"] == []
    with pytest.raises(SeenPairsError):
        evaluate(tuned["student"], spec, device="cpu")


def test_validation_sharing_sources_with_training_is_said():
    from train.shard_index import FrameRef

    train_frames = {"t.tar": [FrameRef("a-0", "/v/a.mp4", 0), FrameRef("b-0", "/v/b.mp4", 0)]}
    val_frames = {"v.tar": [FrameRef("a-9", "/v/a.mp4", 3)]}
    record = training_record(train_frames, val_frames)
    assert record["val_shared_sources"] == ["/v/a.mp4"]
    assert any("1 source(s) feed both training and validation" in w for w in leakage_warnings(record))
    assert leakage_warnings(training_record(train_frames, {"v.tar": [FrameRef("c-0", "/v/c.mp4", 0)]})) == []


def test_imported_benchmark_mixed_in_through_the_cli_is_caught_by_eval(tmp_path, one_torch_thread):
    """`sde import middlebury` -> `sde train distill --mix` -> `sde eval`: refused on the imported pair."""
    from typer.testing import CliRunner

    from cli.main import app

    runner = CliRunner()
    _benchmark_scene(tmp_path / "imported" / "trainingQ", "Seen", 1)
    result = runner.invoke(app, ["import", "middlebury", str(tmp_path / "imported"), "--resolution", "Q",
                                 "--out", str(tmp_path / "mb-shards")])
    assert result.exit_code == 0, result.output
    curated = tmp_path / "curated"
    write_shards(curated, plane_samples(2, 32, 48, 4), per_shard=1)
    run = tmp_path / "run"
    result = runner.invoke(app, ["train", "distill", "--shards", str(curated), "--mix", f"{tmp_path / 'mb-shards'}=0.5",
                                 "--out", str(run), "--config", "tiny", "--steps", "1", "--batch-size", "1",
                                 "--crop", "32", "48", "--num-workers", "0", "--warmup-steps", "0", "--device", "cpu"])
    assert result.exit_code == 0, result.output
    assert "1 middlebury pair(s) (Seen)" in " ".join(result.output.split())
    bench = tmp_path / "bench" / "trainingQ"
    _benchmark_scene(bench, "Seen", 1)
    _benchmark_scene(bench, "Other", 3)
    result = runner.invoke(app, ["eval", str(run / "student"), "--dataset", f"middlebury-Q:{bench}", "--device", "cpu"])
    assert result.exit_code == 2 and "trained on 1 of the 2 middlebury-Q pairs" in " ".join(result.output.split())
    result = runner.invoke(app, ["eval", str(run / "student"), "--dataset", f"middlebury-Q:{bench}", "--device", "cpu",
                                 "--allow-seen", "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["models"][0]["summary"]["seen_in_training"] == 1
