"""``distill --init``: strict start from a checkpoint's weights, frozen parts, the pruning retrain through the trainer."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file
from typer.testing import CliRunner

from cli.train_cmd import train_app
from stereo_data_engine.student.checkpoint import WEIGHTS_FILE, load_student
from train.distill import FEATURE_WEIGHT, PARTS, DistillConfig, init_student, train
from train_shards import plane_samples, write_shards


pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("one_torch_thread")]  # slow: training runs


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("shards")
    write_shards(out, plane_samples(4, 48, 64, 6), per_shard=2)
    return out


@pytest.fixture(scope="module")
def trained(shards, tmp_path_factory) -> Path:
    """A tiny student after a few steps (its BatchNorm statistics moved too)."""
    run = tmp_path_factory.mktemp("a")
    train(_cfg(shards, run, steps=3))
    return run / "student"


def _cfg(shards: Path, out: Path, **kw) -> DistillConfig:
    base = dict(shards=str(shards), out=str(out), student="tiny", steps=2, batch_size=2, crop=(48, 64), num_workers=0,
                shuffle_buffer=0, warmup_steps=0, lr=1e-3, log_every=1, ckpt_every=100, device="cpu")
    base.update(kw)
    return DistillConfig(**base)


def _part(name: str) -> str:
    top = name.split(".")[0]
    return next(p for p, modules in PARTS.items() if top in modules)


def test_init_loads_config_and_weights_bit_for_bit(trained):
    reference = load_student(trained)
    model = init_student(trained)
    assert model.config == reference.config
    a, b = reference.state_dict(), model.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # Not a fresh initialisation that happens to share the config.
    fresh = type(reference)(reference.config).state_dict()
    assert any(not torch.equal(a[k], fresh[k]) for k in a if a[k].is_floating_point())


def test_train_only_refiner_keeps_every_other_tensor_bit_for_bit(shards, trained, tmp_path):
    summary = train(_cfg(shards, tmp_path / "b", student="default", init=str(trained), train_only=("refiner",),
                         steps=3, augment=True))
    before, after = load_student(trained).state_dict(), load_student(summary["student"]).state_dict()
    assert before.keys() == after.keys()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    # Frozen parts: weights and BatchNorm buffers identical; the refiner learned.
    assert changed and {_part(k) for k in changed} == {"refiner"}, sorted(changed)[:5]
    assert any(k.startswith("update.gru") for k in changed)
    run = json.loads((tmp_path / "b" / "run.json").read_text())
    assert run["init"] == str(trained) and run["train_only"] == ["refiner"]


def test_init_mismatch_lists_the_offending_tensors(trained, tmp_path):
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "config.json").write_text((trained / "config.json").read_text())
    state = load_file(str(trained / WEIGHTS_FILE))
    del state["update.gru.convz.weight"]
    state["classifier.weight"] = torch.zeros(1, 2, 3, 3, 3)
    state["extra.weight"] = torch.zeros(4)
    save_file(state, str(broken / WEIGHTS_FILE))
    with pytest.raises(ValueError) as err:
        init_student(broken)
    message = str(err.value)
    assert "--init" in message and "update.gru.convz.weight (16, 32, 3, 3)" in message
    assert "classifier.weight: file (1, 2, 3, 3, 3) vs config (1, 8, 3, 3, 3)" in message
    assert "extra.weight (4,)" in message


def test_init_options_are_validated(shards, trained, tmp_path):
    with pytest.raises(ValueError, match="give init or student, not both"):
        _cfg(shards, tmp_path / "r", init=str(trained))  # student="tiny" from _cfg
    with pytest.raises(ValueError, match="unknown part"):
        _cfg(shards, tmp_path / "r", student="default", init=str(trained), train_only=("gru",))
    with pytest.raises(ValueError, match="hidden_teacher needs init"):
        _cfg(shards, tmp_path / "r", hidden_teacher=str(trained))
    with pytest.raises(FileNotFoundError, match="not a checkpoint folder"):
        train(_cfg(shards, tmp_path / "r", student="default", init=str(tmp_path / "missing")))
    assert not (tmp_path / "r").exists()  # nothing written before the inputs are checked


def test_pruning_retrain_through_the_trainer(shards, trained, tmp_path):
    """prune -> distill --init PRUNED --train-only refiner --hidden-teacher REF --no-init-loss:
    the method's retrain loss (iterations + 0.1 x hidden states), with checkpoints and resume."""
    pytest.importorskip("torch_pruning")
    from train.prune import prune_refiner, save_pruned
    from train.search import take_batches
    from train.loader import AugmentConfig, CuratedShards, make_loader

    reference = load_student(trained)
    stream = CuratedShards(str(shards), augment=AugmentConfig.off(crop=(48, 64)), shuffle_buffer=0)
    result = prune_refiner(reference, take_batches(make_loader(stream, 2), 2), ratio=0.5, round_to=4)
    pruned = save_pruned(result, tmp_path / "pruned")
    assert result.widths_after["hidden"] < result.widths_before["hidden"]

    kw = dict(student="default", init=str(pruned), train_only=("refiner",), hidden_teacher=str(trained),
              init_loss=False, steps=4, ckpt_every=2)
    summary = train(_cfg(shards, tmp_path / "ft", **kw))
    records = [json.loads(line) for line in (tmp_path / "ft" / "metrics.jsonl").read_text().splitlines()]
    assert all(r["loss_hidden"] > 0 for r in records)
    assert all(r["loss"] == pytest.approx(r["loss_disp"] + 0.1 * r["loss_hidden"], rel=1e-5) for r in records)
    tuned = load_student(summary["student"])
    assert tuned.config == result.model.config  # the pruned widths stay
    before, after = load_student(pruned).state_dict(), tuned.state_dict()
    assert {_part(k) for k in before if not torch.equal(before[k], after[k])} == {"refiner"}
    # Resuming the finished run is a no-op with the same options.
    assert train(_cfg(shards, tmp_path / "ft", **kw))["step"] == 4


def test_cli_init_and_train_only(shards, trained, tmp_path):
    args = ["distill", "--shards", str(shards), "--out", str(tmp_path / "run"), "--init", str(trained),
            "--train-only", "refiner", "--train-only", "cost_filter", "--steps", "1", "--batch-size", "1",
            "--crop", "48", "64", "--device", "cpu", "--num-workers", "0", "--warmup-steps", "0", "--gamma", "0.8"]
    result = CliRunner().invoke(train_app, args)
    assert result.exit_code == 0, result.output
    run = json.loads((tmp_path / "run" / "run.json").read_text())
    assert run["train_only"] == ["refiner", "cost_filter"] and run["gamma"] == 0.8 and run["feature_weight"] == FEATURE_WEIGHT
    bad = CliRunner().invoke(train_app, args[:-2] + ["--train-only", "head", "--out", str(tmp_path / "r2")])
    assert bad.exit_code == 2 and "unknown part" in bad.output


def test_synthetic_ground_truth_is_mixed_in_with_its_weight(shards, tmp_path):
    """--synthetic DIR --synthetic-weight w: about w of the samples come from the
    ground-truth folder, with its labels; the run trains on the mixture and resumes."""
    import cv2
    import numpy as np

    from train.distill import training_stream
    from train_shards import shifted_pair

    root = tmp_path / "synthetic"
    for sub in ("left", "right", "disparity"):
        (root / sub).mkdir(parents=True)
    for i in range(3):
        left, right, label = shifted_pair(48, 64, 11, seed=50 + i)
        cv2.imwrite(str(root / "left" / f"s{i}.png"), left[..., ::-1])
        cv2.imwrite(str(root / "right" / f"s{i}.png"), right[..., ::-1])
        np.save(root / "disparity" / f"s{i}.npy", label)
    cfg = _cfg(shards, tmp_path / "run", synthetic=str(root), synthetic_weight=0.3, spatial=False, augment=False)
    stream, _ = training_stream(cfg)
    samples = [s for _, s in zip(range(200), stream.iterate())]
    synthetic = [s for s in samples if s["key"] in ("s0", "s1", "s2")]
    assert 0.2 < len(synthetic) / len(samples) < 0.4
    for s in synthetic:  # the folder's label (11 px), not a curated one (6 px)
        assert torch.all(s["disparity"][s["valid"]] == 11.0)
    plain, parts = training_stream(_cfg(shards, tmp_path / "r2"))
    assert parts == [plain]  # no --synthetic: the shards alone
    summary = train(cfg)
    assert summary["step"] == 2 and json.loads((tmp_path / "run" / "run.json").read_text())["synthetic_weight"] == 0.3
    with pytest.raises(ValueError, match="synthetic_weight"):
        _cfg(shards, tmp_path / "r3", synthetic=str(root), synthetic_weight=1.0)


def test_stereo_feature_teacher_is_the_checkpoints_own_pyramid(shards, trained, tmp_path):
    """torch:CKPT distils a stereo network's own features. A student initialised from the
    same checkpoint with frozen features matches them exactly (zero feature loss); a
    fresh student does not, and learns with loss = disparity + FEATURE_WEIGHT x features."""
    from train.feature_teacher import load_feature_teacher

    teacher = load_feature_teacher(f"torch:{trained}")
    assert teacher.channels == dict(zip((4, 8, 16, 32), load_student(trained).config.feature_channels))
    assert not any(p.requires_grad for p in teacher.parameters()) and not teacher.train().training
    same = dict(student="default", init=str(trained), train_only=("refiner",), feature_teacher=f"torch:{trained}")
    train(_cfg(shards, tmp_path / "same", **same))
    records = [json.loads(line) for line in (tmp_path / "same" / "metrics.jsonl").read_text().splitlines()]
    assert all(r["loss_feat"] == pytest.approx(0.0, abs=1e-9) for r in records)
    train(_cfg(shards, tmp_path / "fresh", feature_teacher=f"torch:{trained}"))
    records = [json.loads(line) for line in (tmp_path / "fresh" / "metrics.jsonl").read_text().splitlines()]
    assert all(r["loss_feat"] > 0 for r in records)
    assert all(r["loss"] == pytest.approx(r["loss_disp"] + FEATURE_WEIGHT * r["loss_feat"], rel=1e-5)
               for r in records)
    with pytest.raises(FileNotFoundError, match="not a student checkpoint folder"):
        load_feature_teacher(f"torch:{tmp_path / 'missing'}")


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # the TorchScript exporter, as train.export uses
def test_onnx_stereo_teacher_features_outputs(shards, tmp_path):
    """onnx:FILE with extra outputs features_4 and features_8 (the left image's): both
    eyes' features (the right's from the swapped pair) from one session run per step,
    and a run that distils them."""
    pytest.importorskip("onnxruntime")
    from torch import nn

    from train.feature_teacher import load_feature_teacher

    class Teacher(nn.Module):  # a siamese feature network, a cost volume it feeds, a disparity
        def __init__(self):
            super().__init__()
            self.feat = nn.Sequential(nn.Conv2d(3, 6, 3, padding=1), nn.ReLU(), nn.AvgPool2d(4))
            self.down = nn.Conv2d(6, 5, 3, stride=2, padding=1)

        def forward(self, left, right):
            fl, fr = self.feat(left / 255), self.feat(right / 255)
            disp = nn.functional.interpolate((fl * fr).sum(1, keepdim=True), scale_factor=4.0)
            return disp, fl, self.down(fl)

    torch.manual_seed(0)
    net = Teacher().eval()
    path = tmp_path / "teacher.onnx"
    x = torch.rand(1, 3, 64, 96) * 255
    names = ("left", "right", "disp", "features_4", "features_8")
    torch.onnx.export(net, (x, x), str(path), input_names=["left", "right"], output_names=list(names[2:]),
                      dynamic_axes={n: {0: "b", 2: "h", 3: "w"} for n in names}, opset_version=17, dynamo=False)
    teacher = load_feature_teacher(f"onnx:{path}")
    assert teacher.channels == {4: 6, 8: 5}
    calls = []
    run = teacher.session.run
    teacher.session.run = lambda *a, **k: calls.append(a[0]) or run(*a, **k)
    left, right = torch.rand(2, 3, 64, 96) * 255, torch.rand(2, 3, 64, 96) * 255
    feats = teacher(torch.cat([left, right]))
    assert calls == [["features_4", "features_8"]]  # once, the disparity not fetched
    with torch.no_grad():
        f4 = torch.cat([net.feat(left / 255), net.feat(right / 255)])
    torch.testing.assert_close(feats[4], f4, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(feats[8], net.down(f4), rtol=1e-4, atol=1e-5)
    summary = train(_cfg(shards, tmp_path / "run", feature_teacher=f"onnx:{path}"))
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert all(r["loss_feat"] > 0 for r in records)
    from stereo_data_engine.student.checkpoint import load_training_state

    # Student widths 16, 16 at strides 4, 8; teacher 6, 5: a projection at both.
    assert set(load_training_state(summary["checkpoint"])["projections"]) == {"4.weight", "4.bias", "8.weight",
                                                                               "8.bias"}
    single = tmp_path / "single.onnx"
    torch.onnx.export(net, (x, x), str(single), input_names=["left", "right"], output_names=["disp", "features"],
                      opset_version=17, dynamo=False)  # the former single-output convention
    with pytest.raises(ValueError, match="rename 'features' to features_<stride>"):
        load_feature_teacher(f"onnx:{single}")
    wrong = tmp_path / "wrong.onnx"
    torch.onnx.export(net, (x, x), str(wrong), input_names=["left", "right"],
                      output_names=["disp", "features_8", "features_16"], opset_version=17, dynamo=False,
                      dynamic_axes={n: {0: "b", 2: "h", 3: "w"} for n in ("left", "right", "disp", "features_8",
                                                                           "features_16")})
    with pytest.raises(ValueError, match="'features_8' is .* not at stride 8"):
        load_feature_teacher(f"onnx:{wrong}")
    with pytest.raises(FileNotFoundError, match="no such ONNX file"):
        load_feature_teacher(f"onnx:{tmp_path / 'none.onnx'}")


def test_resume_compares_the_init_checkpoint_by_content(shards, trained, tmp_path):
    """A run started from ``init`` resumes from a moved copy of that checkpoint (the
    same files under another path: a copied RUN folder), and refuses a checkpoint at
    the same path whose weights changed."""
    import shutil

    from stereo_data_engine.student.checkpoint import save_student

    first = tmp_path / "ckpt-a"
    shutil.copytree(trained, first)
    kw = dict(student="default", steps=2, ckpt_every=1)
    train(_cfg(shards, tmp_path / "run", init=str(first), **kw))
    moved = tmp_path / "ckpt-b"
    first.rename(moved)
    assert train(_cfg(shards, tmp_path / "run", init=str(moved), **kw))["step"] == 2  # resumed: finished
    other = load_student(moved)
    with torch.no_grad():
        next(other.parameters()).add_(1.0)
    save_student(other, moved)
    with pytest.raises(ValueError, match=r"the files of \['init'\] differ"):
        train(_cfg(shards, tmp_path / "run", init=str(moved), **kw))
