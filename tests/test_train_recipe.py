"""``sde train recipe``: the whole chain on CPU with the tiny heavy reference, every stage's output, resume at the first unfinished stage."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

from cli.train_cmd import train_app
from stereo_data_engine.student.checkpoint import load_student
from stereo_data_engine.student.config import StudentConfig
from train.recipe import STAGE_FILE, STAGES, RecipeConfig, run_recipe
from train.search import REFERENCE
from train_shards import recipe_shards

pytest.importorskip("torch_pruning")
pytest.importorskip("onnxruntime")


pytestmark = [pytest.mark.slow, pytest.mark.usefixtures("one_torch_thread")]  # slow: the whole training recipe


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    return recipe_shards(tmp_path_factory.mktemp("shards"))


@pytest.fixture(scope="module")
def recipe_run(shards, tmp_path_factory):
    run = tmp_path_factory.mktemp("recipe") / "run"
    cfg = RecipeConfig.tiny(str(shards / "shard-{000000..000002}.tar"), str(run),
                            val_shards=str(shards / "shard-000003.tar"))
    logs: list[str] = []
    summary = run_recipe(cfg, log=logs.append)
    return cfg, run, summary, logs


def test_the_recipe_writes_every_stage_and_chains_them(recipe_run):
    cfg, run, summary, _ = recipe_run
    for stage in STAGES:
        assert (run / stage / STAGE_FILE).is_file(), stage
    stages = summary["stages"]
    reference = load_student(stages["distill"]["student"])
    assert reference.config == StudentConfig.tiny_heavy()
    assert (run / "search" / "pareto.svg").stat().st_size > 1000
    searched = load_student(stages["search"]["student"])
    # The budget (30% less time than the reference's searched blocks) cannot be met by the
    # reference: some block was replaced, and its weights are the trained candidate's own.
    arch = json.loads((run / "search" / "architecture.json").read_text())
    replaced = {int(b): name for b, name in arch["choice"].items() if name != REFERENCE}
    assert replaced and stages["search"]["chosen"]["delta_time_ms"] < 0
    for block, name in replaced.items():
        trained = load_file(str(run / "search" / "candidates" / f"{block:02d}_{name}" / "block.safetensors"))
        mine = searched.cost_filter.blocks[block].state_dict()
        assert trained.keys() == mine.keys() and all(torch.equal(trained[k], mine[k]) for k in trained)
    # The tune stage trained the assembled student end to end, every part, from the searched weights.
    tune_run = json.loads((run / "tune" / "run.json").read_text())
    assert tune_run["init"] == stages["search"]["student"] and tune_run["train_only"] == []
    tuned_whole = load_student(stages["tune"]["student"])
    assert tuned_whole.config == searched.config
    moved = {k.split(".")[0] for k, v in searched.state_dict().items()
             if v.is_floating_point() and not torch.equal(v, tuned_whole.state_dict()[k])}
    assert {"features", "cost_filter", "context", "update"} <= moved, moved
    pruned = load_student(stages["prune"]["student"])
    assert pruned.config.refiner.hidden < searched.config.refiner.hidden
    assert pruned.config.cost_filter == searched.config.cost_filter
    tuned = load_student(stages["finetune"]["student"])
    assert tuned.config == pruned.config
    # Fine-tuning trained the refiner only, starting from the pruned weights.
    before, after = pruned.state_dict(), tuned.state_dict()
    changed = {k.split(".")[0] for k in before if not torch.equal(before[k], after[k])}
    assert changed == {"context", "update"}
    finetune = json.loads((run / "finetune" / "run.json").read_text())
    assert finetune["init"] == stages["prune"]["student"] and finetune["init_loss"] is False
    assert finetune["hidden_teacher"] == stages["tune"]["student"] and finetune["train_only"] == ["refiner"]
    assert (run / "export" / "student.onnx").is_file() and stages["export"]["parity_max_abs_diff_px"] < 0.05
    for stage in ("distill", "tune", "finetune"):  # validated on the held-out shard at every checkpoint
        records = [json.loads(line) for line in (run / stage / "metrics.jsonl").read_text().splitlines()]
        assert records[-1]["val_pixels"] > 0 and records[-1]["val_epe"] is not None
    assert set(summary["held_out_epe_px"]) == {"distill", "search", "tune", "prune", "finetune"}
    assert json.loads((run / "summary.json").read_text())["held_out_epe_px"] == summary["held_out_epe_px"]


def test_the_recipe_warns_loudly_without_a_feature_teacher(recipe_run):
    from train.recipe import feature_teacher_warning

    cfg, _, summary, logs = recipe_run
    assert cfg.feature_teacher is None
    assert logs[0].startswith("warning: no --feature-teacher") and "WITHOUT feature distillation" in logs[0]
    assert summary["warnings"][0] == logs[0] and summary["feature_teacher"] is None
    # All the planes come from one source: the held-out shard shares it with training, and that is said too.
    assert any("feed both training and validation" in w for w in summary["warnings"][1:])
    assert all(w in logs for w in summary["warnings"])
    assert feature_teacher_warning(dataclasses.replace(cfg, feature_teacher="onnx:teacher.onnx")) is None


def test_a_rerun_resumes_at_the_first_unfinished_stage(recipe_run):
    cfg, run, summary, _ = recipe_run
    marker = run / "finetune" / STAGE_FILE
    marker.unlink()
    (run / "export" / STAGE_FILE).unlink()
    onnx_mtime = (run / "export" / "student.onnx").stat().st_mtime_ns
    search_mtime = (run / "search" / "searched" / "model.safetensors").stat().st_mtime_ns
    logs: list[str] = []
    again = run_recipe(cfg, log=logs.append)
    assert [m for m in logs if m.endswith("running")] == ["finetune: running", "export: running"]
    assert (run / "search" / "searched" / "model.safetensors").stat().st_mtime_ns == search_mtime
    assert (run / "export" / "student.onnx").stat().st_mtime_ns != onnx_mtime
    # The fine-tune run found its finished checkpoint: same weights as the first time.
    assert again["held_out_epe_px"] == summary["held_out_epe_px"]
    with pytest.raises(ValueError, match=r"different \['prune_ratio'\]"):
        run_recipe(RecipeConfig(**{**cfg.to_dict(), "prune_ratio": 0.5, "crop": tuple(cfg.crop),
                                   "search_crop": tuple(cfg.search_crop), "time_size": tuple(cfg.time_size)}))


def test_cli_recipe_validates_before_writing(shards, tmp_path):
    result = CliRunner().invoke(train_app, ["recipe", "--shards", str(shards / "shard-000000.tar"),
                                            "--out", str(tmp_path / "r"), "--preset", "tiny"])
    assert result.exit_code == 2 and "held out" in result.output and not (tmp_path / "r").exists()
    result = CliRunner().invoke(train_app, ["recipe", "--shards", str(shards), "--out", str(tmp_path / "r"),
                                            "--budget-fraction", "1.5"])
    assert result.exit_code == 2 and "budget_fraction" in result.output


def test_every_recipe_and_distill_option_is_documented():
    import typer.main

    commands = typer.main.get_command(train_app).commands
    for name in ("recipe", "distill"):
        undocumented = [p.name for p in commands[name].params if not getattr(p, "help", None)]
        assert not undocumented and commands[name].help, name


def test_a_copied_run_folder_resumes(recipe_run, tmp_path):
    """The whole RUN copied elsewhere (the original moved out of reach): stage records
    hold ``$RUN/`` paths, the fine-tune resumes from its checkpoint although its
    ``init`` and ``hidden_teacher`` now lie under another path, and the held-out EPE
    is the original's. Absolute paths would point into the old folder or refuse."""
    import shutil

    cfg, run, summary, _ = recipe_run
    copy = tmp_path / "copied"
    shutil.copytree(run, copy)
    stage = json.loads((copy / "prune" / STAGE_FILE).read_text())
    assert stage["student"] == "$RUN/prune/pruned"
    (copy / "finetune" / STAGE_FILE).unlink()
    (copy / "export" / STAGE_FILE).unlink()
    hidden = run.with_name(run.name + "-away")
    run.rename(hidden)
    try:
        logs: list[str] = []
        again = run_recipe(dataclasses.replace(cfg, out=str(copy)), log=logs.append)
    finally:
        hidden.rename(run)
    assert [m for m in logs if m.endswith("running")] == ["finetune: running", "export: running"]
    assert again["stages"]["finetune"]["student"] == str(copy / "finetune" / "student")
    assert again["held_out_epe_px"] == summary["held_out_epe_px"]
    finetune = json.loads((copy / "finetune" / "run.json").read_text())
    assert finetune["init"] == str(copy / "prune" / "pruned")  # the new path, accepted by content
