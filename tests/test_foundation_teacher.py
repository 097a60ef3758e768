"""``sde teacher export-foundation`` on a stand-in FoundationStereo checkout, and the onnx: teacher's providers.

The stand-in is a tiny, randomly initialised network written here with
FoundationStereo's layout and interfaces: ``core/extractor.py`` with
``class Feature(args)`` whose ``forward(x)`` returns ``([x4, x8, x16, x32],
vit_feat)`` and sizes its "ViT" input from H, W with Python arithmetic
(imported from a top-level ``Utils.py``), a checkpoint saved as FoundationStereo
saves its own (``{'model': state_dict, 'global_step', 'epoch'}``, the feature
network under ``feature.``) and ``cfg.yaml`` beside it.
"""

from __future__ import annotations

import argparse
import json
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from torch import nn
from typer.testing import CliRunner

from cli import teacher_cmd
from cli.main import app
from train.augment import DEFAULT_CROP
from train.feature_teacher import OnnxFeatureTeacher, load_feature_teacher, onnx_feature_providers
from train.foundation_teacher import DEFAULT_OPSET, DEFAULT_TOLERANCE, checkout_on_path

pytest.importorskip("onnxruntime")
pytestmark = [pytest.mark.usefixtures("one_torch_thread"),
              pytest.mark.filterwarnings("ignore::DeprecationWarning")]  # the TorchScript exporter

H, W = 64, 96
runner = CliRunner()

UTILS = """
import math


def vit_input_size(h, w, multiple=28):
    return int(math.ceil(h / multiple) * multiple), int(math.ceil(w / multiple) * multiple)
"""

EXTRACTOR = """
import torch
import torch.nn as nn
import torch.nn.functional as F

from Utils import vit_input_size

VIT_WIDTH = {"vits": 4, "vitl": 6}


class Feature(nn.Module):
    def __init__(self, args):
        super().__init__()
        vit = VIT_WIDTH[args.vit_size]
        self.stem = nn.Sequential(nn.Conv2d(3, 8, 3, stride=4, padding=1), nn.InstanceNorm2d(8), nn.ReLU())
        self.down8 = nn.Conv2d(8, 12, 3, stride=2, padding=1)
        self.down16 = nn.Conv2d(12, 16, 3, stride=2, padding=1)
        self.down32 = nn.Conv2d(16, 20, 3, stride=2, padding=1)
        self.patch = nn.Conv2d(3, vit, 14, stride=14)
        self.fuse = nn.Conv2d(8 + vit, 8 + vit, 3, padding=1)
        self.d_out = [8 + vit, 12, 16, 20]

    def forward(self, x):
        B, C, H, W = x.shape
        vh, vw = vit_input_size(H, W)
        vit = self.patch(F.interpolate(x, size=(vh, vw), mode="bicubic", align_corners=False))
        vit = F.interpolate(vit, size=(H // 4, W // 4), mode="bilinear", align_corners=True)
        x4 = self.stem(x)
        x8 = self.down8(x4)
        x16 = self.down16(x8)
        x32 = self.down32(x16)
        x4 = self.fuse(torch.cat([x4, vit], dim=1))
        return [x4, x8, x16, x32], vit
"""


def write_checkout(root: Path, extractor: str = EXTRACTOR) -> Path:
    (root / "core").mkdir(parents=True)
    (root / "core" / "extractor.py").write_text(textwrap.dedent(extractor))
    (root / "Utils.py").write_text(textwrap.dedent(UTILS))
    return root


class StandInStereo(nn.Module):
    """The whole network as a checkpoint holds it: the feature network as ``feature``, and more."""

    def __init__(self, feature: nn.Module):
        super().__init__()
        self.feature = feature
        self.classifier = nn.Conv3d(4, 1, 3)


def save_checkpoint(repo: Path, folder: Path, vit_size: str = "vits", **extra) -> tuple[Path, nn.Module]:
    """FoundationStereo's checkpoint format from the stand-in; returns its path and its Feature (eval)."""
    from train.foundation_teacher import ModelArgs

    with checkout_on_path(repo):
        from core.extractor import Feature  # the stand-in checkout's, on sys.path now

        torch.manual_seed(0)
        net = StandInStereo(Feature(ModelArgs(vit_size=vit_size)))
    folder.mkdir(parents=True)
    ckpt = folder / "model_best_bp2.pth"
    torch.save({"model": net.state_dict(), "global_step": 7, "epoch": 1, **extra}, ckpt)
    (folder / "cfg.yaml").write_text(f"vit_size: {vit_size}\nmax_disp: 416\nhidden_dims: [128, 128, 128]\n")
    return ckpt, net.feature.eval()


def foundation_normalised(images: torch.Tensor) -> torch.Tensor:
    """FoundationStereo's input normalisation, written out: x / 255, ImageNet mean and std."""
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    return (images / 255 - mean) / std


def export(repo: Path, ckpt: Path, out: Path, *extra: str):
    return runner.invoke(app, ["teacher", "export-foundation", "--repo", str(repo), "--ckpt", str(ckpt),
                               "--out", str(out), "--height", str(H), "--width", str(W), *extra])


@pytest.fixture
def checkout(tmp_path) -> tuple[Path, Path, nn.Module]:
    repo = write_checkout(tmp_path / "FoundationStereo")
    ckpt, feature = save_checkpoint(repo, tmp_path / "FoundationStereo" / "pretrained_models" / "run")
    return repo, ckpt, feature


def test_exported_features_equal_the_checkouts_own_at_every_stride(checkout, tmp_path):
    """The file read by the training loader gives the stand-in's torch features (both
    eyes, one session run), nothing of the checkout stays imported, and the file
    takes only its export size, saying which to use."""
    repo, ckpt, feature = checkout
    out = tmp_path / "features.onnx"
    result = export(repo, ckpt, out, "--json")
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["channels"] == {"4": 12, "8": 12, "16": 16, "32": 20}
    assert report["unpickled"] is False and "weights_only=False" not in result.output  # tensors only: read safely
    assert not any(name == "core" or name.startswith("core.") or name == "Utils" for name in sys.modules)
    assert str(repo.resolve()) not in sys.path

    teacher = load_feature_teacher(f"onnx:{out}")
    assert isinstance(teacher, OnnxFeatureTeacher) and teacher.channels == {4: 12, 8: 12, 16: 16, 32: 20}
    assert teacher.input_size == (H, W) and not teacher.pair_inputs
    runs = []
    run = teacher.session.run
    teacher.session.run = lambda *a, **k: runs.append(a[0]) or run(*a, **k)
    left, right = torch.rand(2, 3, H, W) * 255, torch.rand(2, 3, H, W) * 255
    feats = teacher(torch.cat([left, right]))
    assert runs == [["features_4", "features_8", "features_16", "features_32"]]  # one run for both eyes
    with torch.no_grad():
        expected, _ = feature(foundation_normalised(torch.cat([left, right])))
    for stride, want in zip((4, 8, 16, 32), expected):
        assert feats[stride].shape == (4, teacher.channels[stride], H // stride, W // stride)
        torch.testing.assert_close(feats[stride], want, rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match=rf"takes {H}x{W} images .* --height {H} --width {W + 32}"):
        teacher(torch.rand(2, 3, H, W + 32) * 255)

    import onnx

    meta = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    assert "non-commercial" in meta["sde.licence"] and meta["sde.source"].endswith("vit_size vits")


def test_a_checkpoint_holding_python_objects_is_unpickled_and_the_log_says_so(tmp_path):
    repo = write_checkout(tmp_path / "fs")
    ckpt, feature = save_checkpoint(repo, tmp_path / "ckpt", args=argparse.Namespace(lr=1e-4))
    out = tmp_path / "features.onnx"
    result = export(repo, ckpt, out)
    assert result.exit_code == 0, result.output
    assert "unpickling it (torch.load with weights_only=False)" in result.output and str(ckpt) in result.output
    images = torch.rand(2, 3, H, W) * 255
    with torch.no_grad():
        want = feature(foundation_normalised(images))[0][0]
    torch.testing.assert_close(load_feature_teacher(f"onnx:{out}")(images)[4], want, rtol=1e-4, atol=1e-4)


def test_a_graph_that_disagrees_with_pytorch_is_not_written(tmp_path):
    """A Feature whose output depends on a value the trace freezes (its first pixel,
    read as a Python float): the parity run on other images catches it, exit 1."""
    frozen = EXTRACTOR.replace("        return [x4, x8, x16, x32], vit",
                               "        x4 = x4 * float(x[0, 0, 0, 0])\n        return [x4, x8, x16, x32], vit")
    repo = write_checkout(tmp_path / "fs", frozen)
    ckpt, _ = save_checkpoint(repo, tmp_path / "ckpt")
    out = tmp_path / "features.onnx"
    result = export(repo, ckpt, out)
    assert result.exit_code == 1, result.output
    assert "ONNX and PyTorch features differ" in result.output and "nothing written" in result.output
    assert not out.exists() and not list(tmp_path.glob("*.tmp"))


def test_bad_checkouts_checkpoints_and_options_give_clear_errors(checkout, tmp_path):
    repo, ckpt, _ = checkout
    out = tmp_path / "f.onnx"

    def error(repo_arg, ckpt_arg, *extra, out_arg=out):
        result = export(repo_arg, ckpt_arg, out_arg, *extra)
        assert result.exit_code == 2, result.output
        assert result.output.startswith("error:") and result.output.count("\n") == 1, result.output
        return result.output

    assert "no such folder" in error(tmp_path / "nowhere", ckpt)
    (tmp_path / "empty").mkdir()
    assert f"expected {tmp_path / 'empty'}/core/extractor.py" in error(tmp_path / "empty", ckpt)
    broken = write_checkout(tmp_path / "broken", "import a_dependency_not_installed\n")
    assert "cannot import core.extractor" in error(broken, ckpt) and "a_dependency_not_installed" in error(broken, ckpt)
    classless = write_checkout(tmp_path / "classless", "X = 1\n")
    assert "has no nn.Module class 'Feature'" in error(classless, ckpt)
    assert "no such file (FoundationStereo's released .pth" in error(repo, tmp_path / "none.pth")
    lone = tmp_path / "lone" / "model.pth"
    lone.parent.mkdir()
    lone.write_bytes(ckpt.read_bytes())
    assert "cfg.yaml: no such file" in error(repo, lone)
    (lone.parent / "cfg.yaml").write_text("vit_size: vitl\n")  # the checkpoint is a vits
    assert "do not fit Feature(cfg) (vit_size='vitl')" in error(repo, lone)
    (lone.parent / "cfg.yaml").write_text("vit_size: vits\n")
    torch.save({"state_dict": {}}, lone)
    assert "a dict whose 'model' is the network's state dict; found ['state_dict']" in error(repo, lone)
    torch.save({"model": {"classifier.weight": torch.zeros(1)}}, lone)
    assert "no 'feature.*' weights" in error(repo, lone)
    lone.write_bytes(b"not a checkpoint")
    assert "not a torch.save file (a zip archive), so not read" in error(repo, lone)
    assert "--height must be a positive multiple of 32" in error(repo, ckpt, "--height", "100")
    assert "must end in .onnx" in error(repo, ckpt, out_arg=tmp_path / "f.bin")
    assert not out.exists()


def test_providers_follow_the_training_device():
    cuda, cpu = "CUDAExecutionProvider", "CPUExecutionProvider"
    assert onnx_feature_providers("cpu", [cuda, cpu]) == ([cpu], None)
    assert onnx_feature_providers("cuda:1", [cuda, cpu]) == ([(cuda, {"device_id": 1}), cpu], None)
    assert onnx_feature_providers("cuda", [cuda, cpu]) == ([(cuda, {"device_id": 0}), cpu], None)
    providers, note = onnx_feature_providers("cuda:0", ["AzureExecutionProvider", cpu])
    assert providers == [cpu] and "no CUDAExecutionProvider (install onnxruntime-gpu)" in note
    providers, note = onnx_feature_providers("mps", [cpu])
    assert providers == [cpu] and "no provider for mps" in note


def test_a_cuda_run_without_the_cuda_provider_falls_back_to_the_cpu_once(checkout, tmp_path):
    import onnxruntime as ort

    if "CUDAExecutionProvider" in ort.get_available_providers():
        pytest.skip("this onnxruntime has the CUDA provider: the fallback is not reachable")
    repo, ckpt, _ = checkout
    out = tmp_path / "features.onnx"
    assert export(repo, ckpt, out).exit_code == 0
    with pytest.warns(RuntimeWarning, match="runs on the CPU: this onnxruntime has no CUDAExecutionProvider") as seen:
        teacher = load_feature_teacher(f"onnx:{out}", device="cuda")
    assert len(seen) == 1 and teacher.session.get_providers() == ["CPUExecutionProvider"]
    assert teacher.cuda_device_id is None
    images = torch.rand(2, 3, H, W) * 255
    torch.testing.assert_close(teacher(images)[8], load_feature_teacher(f"onnx:{out}")(images)[8])


def test_cli_defaults_are_the_librarys():
    """cli/teacher_cmd.py writes them out so that the CLI starts without torch."""
    assert (teacher_cmd.DEFAULT_HEIGHT, teacher_cmd.DEFAULT_WIDTH) == DEFAULT_CROP
    assert (teacher_cmd.DEFAULT_OPSET, teacher_cmd.DEFAULT_TOLERANCE) == (DEFAULT_OPSET, DEFAULT_TOLERANCE)


@pytest.mark.slow
def test_distillation_runs_with_the_exported_teacher(tmp_path):
    """`sde train distill --feature-teacher onnx:FILE` on the exported stand-in: the 48x64
    crop padded to 64x64, the size the file was exported for; the feature term is live."""
    from train.distill import DistillConfig, train
    from train_shards import plane_samples, write_shards

    repo = write_checkout(tmp_path / "fs")
    ckpt, _ = save_checkpoint(repo, tmp_path / "ckpt")
    teacher = tmp_path / "features.onnx"
    result = runner.invoke(app, ["teacher", "export-foundation", "--repo", str(repo), "--ckpt", str(ckpt),
                                 "--out", str(teacher), "--height", "64", "--width", "64"])
    assert result.exit_code == 0, result.output
    shards = tmp_path / "shards"
    write_shards(shards, plane_samples(4, 48, 64, 6, image_format="jpg"), per_shard=2)
    cfg = DistillConfig(shards=str(shards), out=str(tmp_path / "run"), student="tiny", steps=2, batch_size=2,
                        crop=(48, 64), num_workers=0, shuffle_buffer=0, warmup_steps=1, log_every=1, ckpt_every=2,
                        device="cpu", feature_teacher=f"onnx:{teacher}", feature_weight=1.0)
    train(cfg)
    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert len(records) == 2 and all(r["loss_feat"] > 0 for r in records)
