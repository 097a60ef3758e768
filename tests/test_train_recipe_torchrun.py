"""``sde train recipe`` under torchrun, two gloo ranks on the CPU: the search's training shared, rank 0 alone writing the records, resume, a failure ending every rank."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from stereo_data_engine.student.checkpoint import load_training_state
from train.recipe import STAGE_FILE, STAGES, RecipeConfig
from train_shards import recipe_shards

pytest.importorskip("torch_pruning")
pytest.importorskip("onnxruntime")

pytestmark = pytest.mark.slow  # three launches of two processes each

ROOT = Path(__file__).resolve().parents[1]

# Loaded by every process of a launch (sitecustomize on PYTHONPATH): records each file
# it opens for writing under $SDE_TEST_WATCH, one line per open, in writes-<RANK>.txt.
# An observation of what each rank really writes; nothing is replaced.
_WRITE_AUDIT = '''
import os, sys
_watch, _log = os.environ["SDE_TEST_WATCH"], os.path.join(os.environ["SDE_TEST_WRITES"],
                                                          "writes-" + os.environ.get("RANK", "agent") + ".txt")
def _audit(event, args):
    if event != "open" or not isinstance(args[0], (str, os.PathLike)):
        return
    path, mode, flags = os.fspath(args[0]), args[1], args[2]
    writing = any(c in mode for c in "wax+") if isinstance(mode, str) else bool(flags & (os.O_WRONLY | os.O_RDWR))
    if writing and path.startswith(_watch):
        with open(_log, "a") as fh:
            fh.write(os.path.relpath(path, _watch) + "\\n")
sys.addaudithook(_audit)
'''


def _launch(argv: list[str], run: Path, tmp: Path, timeout: float = 150) -> tuple[int, str, dict[str, list[str]]]:
    """Run ``argv`` (a command line after ``python``) with OMP_NUM_THREADS=1 and the write
    audit; returns (exit code, output, {rank: files opened for writing under ``run``})."""
    audit = tmp / "audit"
    audit.mkdir(parents=True)
    (audit / "sitecustomize.py").write_text(_WRITE_AUDIT)
    writes = tmp / "writes"
    writes.mkdir()
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "SDE_TEST_WATCH": str(run),
           "SDE_TEST_WRITES": str(writes), "PYTHONPATH": os.pathsep.join([str(audit), str(ROOT)])}
    proc = subprocess.Popen([sys.executable, *argv], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        output = proc.communicate(timeout=timeout)[0]
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)  # the launcher and both ranks
        output = proc.communicate()[0]
        pytest.fail(f"still running after {timeout} s (a rank left waiting?):\n{output[-3000:]}")
    by_rank = {f.stem.removeprefix("writes-"): f.read_text().splitlines() for f in writes.glob("writes-*.txt")}
    return proc.returncode, output, by_rank


def _recipe(shards: Path, run: Path, tmp: Path) -> tuple[int, str, dict[str, list[str]]]:
    """``sde train recipe --preset tiny`` (fewer steps) on two CPU ranks."""
    return _launch(["-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", "-m", "cli.main",
                    "train", "recipe", "--shards", str(shards / "shard-{000000..000002}.tar"),
                    "--val-shards", str(shards / "shard-000003.tar"), "--out", str(run), "--preset", "tiny",
                    "--distill-steps", "6", "--finetune-steps", "2", "--search-steps", "3"], run, tmp)


def _trained_lines(output: str) -> list[tuple[str, str]]:
    """(rank, candidate) of every ``rank R: candidate i/n NAME: trained`` line."""
    return [(line.split(":")[0].removeprefix("rank "), line.split()[4].rstrip(":")) for line in output.splitlines()
            if line.startswith("rank ") and ": candidate " in line and line.endswith(": trained")]


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    return recipe_shards(tmp_path_factory.mktemp("shards"))


@pytest.fixture(scope="module")
def torchrun_run(shards, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("torchrun")
    run = tmp / "run"
    code, output, writes = _recipe(shards, run, tmp)
    assert code == 0, output[-4000:]
    return run, output, writes


def test_both_ranks_share_the_search_and_rank_0_alone_writes_the_records(torchrun_run):
    run, output, writes = torchrun_run
    for stage in STAGES:
        assert (run / stage / STAGE_FILE).is_file(), stage
    assert (run / "summary.json").is_file() and (run / "export" / "student.onnx").is_file()
    # Every trained candidate was trained exactly once, and each rank trained some.
    table = pq.read_table(run / "search" / "candidates.parquet").to_pylist()
    trained = {f"{r['block']:02d}_{r['name']}" for r in table if r["status"] == "trained"}
    lines = _trained_lines(output)
    assert Counter(name for _, name in lines) == Counter(trained), output[-3000:]
    records = {name: json.loads((run / "search" / "candidates" / name / "spec.json").read_text()) for name in trained}
    assert {name: str(rec["trainer_rank"]) for name, rec in records.items()} == {n: r for r, n in lines}
    assert {rec["trainer_rank"] for rec in records.values()} == {0, 1}
    # What each rank opened for writing: rank 1 its own candidates' records only (the weights
    # are written by safetensors' native code, not seen here); rank 0 each record once.
    mine = Counter(f"search/candidates/{n}/spec.json.tmp" for n, rec in records.items() if rec["trainer_rank"] == 1)
    assert Counter(writes["1"]) == mine
    main = Counter(writes["0"])
    assert main["summary.json"] == 1 and main["recipe.json"] == 1
    assert all(main[f"{stage}/{STAGE_FILE}.tmp"] == 1 for stage in STAGES)
    timed = sum(r["status"] != "reference" for r in table)
    assert main["search/timing.json"] == timed  # one write per candidate timed, by rank 0 alone
    assert all(main[f"search/candidates/{n}/measure.json"] == 1 for n in trained)  # Δerror on rank 0
    assert "agent" not in writes  # the launcher wrote nothing
    # One line per stage (rank 0 logs), and both trainer stages ran data-parallel on 2 ranks.
    assert [line for line in output.splitlines() if line.endswith(": running")] == [f"{s}: running" for s in STAGES]
    for stage in ("distill", "finetune"):
        newest = sorted((run / stage / "checkpoints").iterdir())[-1]
        assert load_training_state(newest)["data"]["world_size"] == 2
    timing = json.loads((run / "search" / "timing.json").read_text())
    assert len(timing) == 1  # one device, one clock
    chosen = json.loads((run / "search" / STAGE_FILE).read_text())["chosen"]
    assert chosen["delta_time_ms"] <= chosen["budget_ms"]


def test_a_run_cut_mid_search_resumes_under_torchrun(torchrun_run, shards, tmp_path):
    """The search as a kill during rank 1's last candidate leaves it: every candidate
    timed, that one missing, nothing selected. The later stages keep their markers (they
    ran under torchrun above; the relaunch stays short) and are not re-run."""
    original, _, _ = torchrun_run
    run = tmp_path / "run"
    shutil.copytree(original, run)
    candidates = run / "search" / "candidates"
    records = {d.name: json.loads((d / "spec.json").read_text()) for d in candidates.iterdir()}
    cut = sorted(n for n, rec in records.items() if rec["trainer_rank"] == 1)[-1]
    shutil.rmtree(candidates / cut)
    for leftover in ("searched", "architecture.json", "pareto.json", "pareto.svg", "candidates.parquet", STAGE_FILE):
        path = run / "search" / leftover
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    (run / "summary.json").unlink()

    code, output, writes = _recipe(shards, run, tmp_path)
    assert code == 0, output[-4000:]
    assert [line for line in output.splitlines() if line.endswith(": running")] == ["search: running"]
    assert all(f"{stage}: done" in output for stage in ("distill", "prune", "finetune", "export"))
    assert _trained_lines(output) == [("1", cut)]  # the others were found finished
    assert json.loads((candidates / cut / "spec.json").read_text())["trainer_rank"] == 1
    assert "search/timing.json" not in writes["0"]  # every candidate's timing was stored
    assert Counter(writes["0"])["summary.json"] == 1 and Counter(writes["1"]) == {
        f"search/candidates/{cut}/spec.json.tmp": 1}
    assert all((run / stage / STAGE_FILE).is_file() for stage in STAGES)


_CHANGED_CONFIG = """
import json, sys
from pathlib import Path
from train.recipe import RecipeConfig, run_recipe
saved = json.loads((Path(sys.argv[1]) / "recipe.json").read_text())
try:
    run_recipe(RecipeConfig.from_dict({**saved, "prune_ratio": 0.5}))
except ValueError as exc:
    print(f"ValueError: {exc}")
"""


def test_a_refused_config_ends_every_rank(shards, tmp_path):
    """Rank 0 refuses the changed recipe.json; rank 1 gets the same kind of error instead
    of waiting. Two processes without torchrun (whose agent would end rank 1 anyway)."""
    run = tmp_path / "run"
    run.mkdir()
    started = RecipeConfig.tiny(str(shards / "shard-{000000..000002}.tar"), str(run),
                                val_shards=str(shards / "shard-000003.tar"))
    (run / "recipe.json").write_text(json.dumps(started.to_dict()))  # as a first run leaves it
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    procs = []
    for rank in range(2):
        env = {**os.environ, "RANK": str(rank), "LOCAL_RANK": str(rank), "WORLD_SIZE": "2",
               "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
        procs.append(subprocess.Popen([sys.executable, "-c", _CHANGED_CONFIG, str(run)], env=env, cwd=ROOT,
                                      stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
    try:
        outputs = [p.communicate(timeout=60)[0] for p in procs]
    finally:
        for p in procs:
            p.kill()
    assert [p.returncode for p in procs] == [0, 0], outputs
    assert "ValueError: " in outputs[0] and "different ['prune_ratio']" in outputs[0], outputs
    assert "ValueError: the recipe.json check failed on rank 0: " in outputs[1], outputs
    assert "different ['prune_ratio']" in outputs[1]
