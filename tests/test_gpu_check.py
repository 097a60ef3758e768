"""``benchmarks/gpu_check.py``: the device check's command, run at its tiny size on the CPU.

The whole script runs once as the device runs it (a child process, ``--tiny
--out FILE``): every part is there and measured, the heavy reference is
slower than the student at this size too (tiny-heavy against tiny, 96x160:
about 1.6-1.9x here), the ``sde curate`` part pushed frames through a model
teacher and a model mono. The harness itself (a failing part reported while
the others run; the time guard; bad options) is checked in-process on the
cheapest part.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks import gpu_check

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("gpu_check") / "gpu_check.json"
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    res = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "gpu_check.py"), "--tiny", "--out", str(out)],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    printed = json.loads(res.stdout)
    assert json.loads(out.read_text()) == printed  # --out writes what is printed
    return printed


def _positive(value) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value) and value > 0


@pytest.mark.slow
def test_every_part_is_measured_at_the_tiny_size(tiny_run):
    parts = tiny_run["parts"]
    assert list(parts) == list(gpu_check.PARTS)
    for name, part in parts.items():
        assert "error" not in part and "skipped" not in part, (name, part)
    env = tiny_run["environment"]
    assert env["device_type"] == "cpu" and env["torch"] and "cudnn_benchmark" in env

    student = parts["student"]
    assert student["config"] == "tiny" and student["input_bchw"] == [1, 3, 96, 160]
    timing = student["fp32"]  # the CPU runs float32; CUDA fp16_autocast and bf16_autocast
    assert timing["repeats"] == gpu_check.TINY.repeats and timing["timer"] == "perf_counter"
    assert all(_positive(timing[k]) for k in ("latency_ms_median", "latency_ms_mean", "latency_ms_min"))
    assert timing["latency_ms_min"] <= timing["latency_ms_median"]

    heavy = parts["heavy"]
    assert heavy["config"] == "tiny-heavy" and _positive(heavy["fp32"]["latency_ms_median"])
    assert heavy["heavy_over_student_params_ratio"] > 1
    assert heavy["heavy_over_student_latency_ratio"]["fp32"] > 1  # really heavier, timed in the same rounds

    train = parts["train_step"]
    assert train["batch"] == 2 and train["crop_hw"] == [64, 128] and train["precision"] == "fp32"
    assert _positive(train["samples_per_s"]) and _positive(train["step_ms_median"])
    assert math.isfinite(train["final_loss"])
    assert train["samples_per_s"] == pytest.approx(2 / (train["step_ms_median"] / 1000), rel=1e-3)


@pytest.mark.slow
def test_the_curate_part_runs_frames_through_model_backends(tiny_run):
    curate = tiny_run["parts"]["curate"]
    assert curate["frames_total"] == gpu_check.TINY.clip_frames
    assert curate["frames_through_models"] > 0
    assert curate["stage_s"]["teacher"] > 0 and curate["stage_s"]["mono"] > 0
    assert 0 < curate["model_share_of_engine_wall"] <= 1
    assert curate["gpu_share_of_engine_wall"] == curate["model_share_of_engine_wall"]  # no GPU: the model share
    assert 0 < curate["model_share_of_command_wall"] < curate["model_share_of_engine_wall"]
    trt = tiny_run["parts"]["student_tensorrt"]
    assert trt["status"] in ("not installed", "needs CUDA"), trt  # no GPU here


def test_a_failing_part_is_reported_and_the_others_still_run(monkeypatch, tmp_path, capsys):
    def broken(ctx):
        raise RuntimeError("planted failure")

    monkeypatch.setitem(gpu_check.PART_FUNCTIONS, "student", broken)
    out = tmp_path / "check.json"
    code = gpu_check.main(["--tiny", "--parts", "student,student_tensorrt", "--out", str(out)])
    report = json.loads(out.read_text())
    assert code == 1
    assert report["parts"]["student"]["error"] == "RuntimeError: planted failure"
    assert "status" in report["parts"]["student_tensorrt"]
    assert "heavy" not in report["parts"]  # only the parts asked for


def test_the_time_guard_skips_parts_that_do_not_fit(capsys):
    assert gpu_check.main(["--tiny", "--parts", "heavy,curate", "--budget-s", "1"]) == 0
    parts = json.loads(capsys.readouterr().out)["parts"]
    assert set(parts) == {"heavy", "curate"}
    assert all(p["skipped"].startswith("time guard:") for p in parts.values())


@pytest.mark.parametrize("argv, message", [(["--parts", "student,bogus"], "unknown part(s) ['bogus']"),
                                            (["--budget-s", "0"], "--budget-s must be > 0")])
def test_bad_options_say_what_is_wrong(argv, message):
    with pytest.raises(SystemExit, match=re.escape(message)):
        gpu_check.main(argv)
