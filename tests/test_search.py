"""Blockwise search of the cost filter on the tiny config (CPU, 64x96 inputs)."""

from __future__ import annotations

import copy
import dataclasses
import itertools
import json
import random

import numpy as np
import pytest
import torch

from stereo_data_engine.student.checkpoint import WEIGHTS_FILE, load_student, save_student
from stereo_data_engine.student.config import BlockSpec, StudentConfig
from stereo_data_engine.student.model import StudentStereo
from train.search import (
    REFERENCE,
    InfeasibleBudget,
    SearchSettings,
    batches_fingerprint,
    block_error,
    build_candidate,
    candidate_name,
    candidate_specs,
    capture_filter_inputs,
    compose_blocks,
    file_sha256,
    load_batches,
    load_restriction,
    measure_delta_time,
    pareto_front,
    plot_pareto,
    run_candidate_task,
    run_search,
    save_batches,
    search_space,
    select_architecture,
    train_candidate,
)


def stereo_batches(n: int, b: int = 2, h: int = 64, w: int = 96, seed: int = 0) -> list[dict]:
    """Blocky random textures, right = left shifted by an integer disparity per image
    (2..9 px); label = that disparity, valid where the right view sees the pixel."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        lefts, rights, disps, valids = [], [], [], []
        for _ in range(b):
            d = int(rng.integers(2, 10))
            tex = rng.integers(0, 256, size=(h // 2, (w + d) // 2 + 1, 3)).repeat(2, 0).repeat(2, 1)
            left, right = tex[:, :w], tex[:, d : d + w]
            valid = np.broadcast_to(np.arange(w) >= d, (h, w))
            lefts.append(left), rights.append(right)
            disps.append(np.full((h, w), d, np.float32)), valids.append(valid)
        out.append({
            "left": torch.tensor(np.stack(lefts), dtype=torch.float32).permute(0, 3, 1, 2),
            "right": torch.tensor(np.stack(rights), dtype=torch.float32).permute(0, 3, 1, 2),
            "disparity": torch.tensor(np.stack(disps))[:, None],
            "valid": torch.tensor(np.stack(valids))[:, None],
        })
    return out


def calibrated_reference(seed: int = 0) -> StudentStereo:
    """A tiny model whose BatchNorm statistics were measured on data (a random init's
    unit running variance leaves every activation near zero, an unrealistic target)."""
    torch.manual_seed(seed)
    model = StudentStereo(StudentConfig.tiny())
    bns = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    for bn in bns:
        bn.momentum = None  # cumulative average over the calibration batches
    model.train()
    with torch.no_grad():
        for batch in stereo_batches(4, seed=100 + seed):
            model(batch["left"], batch["right"], iters=0)
    for bn in bns:
        bn.momentum = 0.1
    return model.eval()


@pytest.fixture(scope="module")
def reference():
    return calibrated_reference()


@pytest.fixture(scope="module")
def reference_dir(reference, tmp_path_factory):
    return save_student(reference, tmp_path_factory.mktemp("ref") / "ckpt")


# --- the block split ---------------------------------------------------------------------
@pytest.mark.slow
def test_composing_the_blocks_reproduces_the_filter(reference):
    batch = stereo_batches(1)[0]
    volume, guides = capture_filter_inputs(reference, batch["left"], batch["right"])
    assert volume.shape[1] == reference.config.volume_channels
    with torch.no_grad():
        whole, whole_trace = reference.cost_filter(volume, guides, return_intermediates=True)
        composed, trace = compose_blocks(reference.cost_filter, volume, guides)
    assert len(trace) == len(reference.config.cost_filter)
    assert torch.equal(composed, whole)
    for a, b in zip(trace, whole_trace):
        assert torch.equal(a.input, b.input) and torch.equal(a.output, b.output)
        assert (a.skip is None) == (b.skip is None)
    # Each block's input is exactly the previous block's output (+ its skip): the split has no gaps.
    for prev, nxt in itertools.pairwise(trace):
        expected = prev.output if prev.skip is None else prev.output + prev.skip
        assert torch.equal(nxt.input, expected)
    # A prefix stops where asked.
    _, prefix = compose_blocks(reference.cost_filter, volume, guides, upto=3)
    assert len(prefix) == 4 and torch.equal(prefix[3].output, trace[3].output)


@pytest.mark.slow
def test_filter_inputs_are_the_models_own(reference):
    """The captured volume and guides are exactly what the model feeds its filter."""
    batch = stereo_batches(1)[0]
    volume, guides = capture_filter_inputs(reference, batch["left"], batch["right"])
    seen = []
    handle = reference.cost_filter.register_forward_pre_hook(lambda m, args: seen.append(args))
    try:
        with torch.no_grad():
            reference(batch["left"], batch["right"], iters=0)
    finally:
        handle.remove()
    assert torch.equal(seen[0][0], volume)
    assert len(guides) == 4 and all(torch.equal(a, b) for a, b in zip(seen[0][1], guides))


# --- candidate space -----------------------------------------------------------------------
def test_candidate_space_keeps_signatures_and_is_complete():
    config = StudentConfig.tiny()
    for i, spec in enumerate(config.cost_filter):
        space = candidate_specs(spec)
        assert spec not in space and space
        assert all(s.signature == spec.signature for s in space)
        names = [candidate_name(s) for s in space]
        assert len(set(names)) == len(names) and all("." not in n and "/" not in n for n in names)
        kinds = {s.kind for s in space}
        if spec.kind == "disp_transformer":
            assert kinds == {"disp_transformer"}
            # 6 layers x 2 head counts x 2 FFN ratios, minus the reference itself.
            assert len(space) == 6 * 2 * 2 - 1
        else:
            assert {"conv3d", "apc", "res3d"} <= kinds  # res3d at least at 0.5x width
            assert ("excite" in kinds) == (spec.resample == "none" and spec.kind != "excite")
            assert {s.disp_kernel for s in space if s.kind == "apc"} == {3, 9, 17}
            mids = {s.mid_channels for s in space if s.kind == "conv3d"}
            assert mids <= {spec.out_channels // 2, spec.out_channels, 2 * spec.out_channels}
    # Heads that do not split the width into even parts are skipped, not errors.
    odd = BlockSpec("disp_transformer", 12, 12, layers=1, heads=2, ffn_ratio=2)
    assert all(s.heads == 2 for s in candidate_specs(odd))


def test_restriction_file(tmp_path):
    config = StudentConfig.tiny()
    file = tmp_path / "cands.json"
    file.write_text(json.dumps({"blocks": {"1": ["apc-d3", "res3d"], "4": []}, "exclude": ["7:apc-d3"],
                                "kinds": ["apc", "res3d", "disp_transformer"]}))
    space = search_space(config, load_restriction(file))
    by_block = {}
    for c in space:
        by_block.setdefault(c.block, set()).add(c.name)
    assert by_block[1] == {"apc-d3", "res3d"}
    assert 4 not in by_block
    assert "apc-d3" not in by_block[7] and "apc-d9" in by_block[7]
    assert all(c.spec.kind in ("apc", "res3d") for c in space)
    file.write_text(json.dumps({"blocks": {"1": ["nope"]}}))
    with pytest.raises(ValueError, match="no candidate"):
        search_space(config, load_restriction(file))
    file.write_text(json.dumps({"block": {}}))
    with pytest.raises(ValueError, match="unknown key"):
        load_restriction(file)
    file.write_text(json.dumps({"kinds": ["conv2d"]}))
    with pytest.raises(ValueError, match="unknown kind"):
        load_restriction(file)


# --- training a candidate ------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("block, spec_fields", [(2, {"kind": "apc", "disp_kernel": 3}),
                                                (7, {"kind": "apc", "disp_kernel": 3})])
def test_trained_candidate_reduces_its_error(reference, block, spec_fields):
    """Block 2 (intermediate): L2 to the reference block's output. Block 7 (last):
    smooth-L1 of the resulting disparity against the labels. Held-out batches."""
    ref_spec = reference.config.cost_filter[block]
    spec = BlockSpec(in_channels=ref_spec.in_channels, out_channels=ref_spec.out_channels,
                     resample=ref_spec.resample, **spec_fields)
    train, held_out = stereo_batches(3, seed=1), stereo_batches(2, seed=2)
    before = block_error(reference, block, build_candidate(reference, block, spec), held_out)
    module, record = train_candidate(reference, block, spec, train, steps=40, lr=1e-2)
    after = block_error(reference, block, module, held_out)
    assert record.train_loss < record.initial_loss
    assert after < 0.8 * before, (before, after)
    # The reference is untouched.
    assert reference.cost_filter.blocks[block].spec == ref_spec


# --- the integer program -------------------------------------------------------------------
def _brute_force(rows, budget):
    blocks = sorted({r["block"] for r in rows})
    per_block = [[r for r in rows if r["block"] == b] for b in blocks]
    best = None
    for combo in itertools.product(*per_block):
        t = sum(r["delta_time_ms"] for r in combo)
        e = sum(r["delta_error"] for r in combo)
        if t <= budget + 1e-9 and (best is None or (e, t) < (best[0], best[1])):
            best = (e, t, tuple(r["name"] for r in combo))
    return best


def _random_table(rng: random.Random, blocks: int, per_block: int) -> list[dict]:
    rows = []
    for b in range(blocks):
        rows.append({"block": b, "name": REFERENCE, "delta_error": 0.0, "delta_time_ms": 0.0})
        for j in range(per_block):
            rows.append({"block": b, "name": f"c{j}", "delta_error": round(rng.uniform(-0.05, 1.0), 3),
                         "delta_time_ms": round(rng.uniform(-5.0, 1.0), 2)})
    return rows


def test_ilp_matches_brute_force():
    rng = random.Random(7)
    for trial in range(12):
        rows = _random_table(rng, blocks=rng.randint(2, 4), per_block=rng.randint(1, 4))
        fastest = sum(min(r["delta_time_ms"] for r in rows if r["block"] == b) for b in {r["block"] for r in rows})
        for budget in (0.0, fastest / 2, fastest + 0.01, fastest, 3.0):
            sel = select_architecture(rows, budget)
            e, t, _ = _brute_force(rows, budget)
            assert sel.delta_error == pytest.approx(e, abs=1e-9), (trial, budget)
            assert sel.delta_time_ms <= budget + 1e-6
            assert sel.delta_time_ms == pytest.approx(t, abs=1e-9)  # ties go to the faster one


def test_ilp_known_optimum_and_reference_row():
    # Block 0: "a" is cheap in error but barely faster; "b" fast but costly. Block 1: "c" is free speed.
    rows = [
        {"block": 0, "name": "a", "delta_error": 0.1, "delta_time_ms": -1.0},
        {"block": 0, "name": "b", "delta_error": 0.5, "delta_time_ms": -4.0},
        {"block": 1, "name": "c", "delta_error": 0.0, "delta_time_ms": -2.0},
        {"block": 1, "name": "d", "delta_error": 0.3, "delta_time_ms": -3.0},
    ]  # no reference rows: they are added with zero deltas
    sel = select_architecture(rows, 0.0)
    assert sel.choice == ("reference", "c")  # zero error; "c" wins the tie on time
    assert select_architecture(rows, -3.0).choice == ("a", "c")
    sel = select_architecture(rows, -6.0)
    assert sel.choice == ("b", "c") and sel.delta_error == pytest.approx(0.5)
    assert select_architecture(rows, -7.0).choice == ("b", "d")
    with pytest.raises(InfeasibleBudget, match=r"-7\.000"):
        select_architecture(rows, -7.5)
    # A block absent from the table still gets its reference.
    sel = select_architecture(rows, 0.0, num_blocks=3)
    assert sel.blocks == (0, 1, 2) and sel.choice[2] == REFERENCE


def test_pareto_front_is_the_brute_force_front():
    rows = _random_table(random.Random(3), blocks=3, per_block=3)
    points = pareto_front(rows)
    combos = [
        (sum(r["delta_time_ms"] for r in c), sum(r["delta_error"] for r in c))
        for c in itertools.product(*[[r for r in rows if r["block"] == b] for b in range(3)])
    ]
    front = sorted({(t, e) for t, e in combos
                    if not any((t2 <= t and e2 <= e) and (t2 < t or e2 < e) for t2, e2 in combos)}, reverse=True)
    got = [(p.delta_time_ms, p.delta_error) for p in points]
    assert len(got) == len(front)
    for (t, e), (t2, e2) in zip(got, front):
        assert t == pytest.approx(t2) and e == pytest.approx(e2)


def test_pareto_plot_draws_the_front_the_swaps_and_the_chosen_point(tmp_path):
    """A stand-alone SVG (parsed as XML): one dot per front point, at the front's
    own coordinates (larger Δerror drawn higher), a step line through them, the
    trained swaps in grey (those without a Δerror left out), the chosen one ringed."""
    from xml.etree import ElementTree

    rows = _random_table(random.Random(3), blocks=3, per_block=3)
    front = pareto_front(rows)
    chosen = front[len(front) // 2]
    swaps = [{**r, "status": "trained"} for r in rows if r["name"] != REFERENCE]
    swaps.append({"block": 9, "name": "slow", "status": "slower", "delta_error": None, "delta_time_ms": 2.0})
    path = plot_pareto(front, swaps, tmp_path / "pareto.svg", chosen)
    svg = ElementTree.parse(path).getroot()
    ns = {"s": "http://www.w3.org/2000/svg"}
    circles = {k: svg.findall(f".//s:circle[@class='{k}']", ns) for k in ("points", "steps", "ring")}
    assert len(circles["points"]) == len(swaps) - 1
    assert len(circles["steps"]) == len(front) and len(circles["ring"]) == 2  # the reference and the chosen
    xy = [(float(c.get("cx")), float(c.get("cy"))) for c in circles["steps"]]
    for (a, b), (p, q) in zip(zip(front, front[1:]), zip(xy, xy[1:])):
        assert (p[0] < q[0]) == (a.delta_time_ms < b.delta_time_ms)
        assert (p[1] > q[1]) == (a.delta_error < b.delta_error)  # SVG y grows downwards
    rings = [(float(c.get("cx")), float(c.get("cy"))) for c in circles["ring"]]
    assert xy[len(front) // 2] in rings
    assert svg.find(".//s:polyline[@class='steps']", ns) is not None and svg.find("s:style", ns) is not None


def test_ilp_rejects_bad_tables():
    with pytest.raises(ValueError, match="non-finite"):
        select_architecture([{"block": 0, "name": "x", "delta_error": float("nan"), "delta_time_ms": 0.0}], 0.0)
    with pytest.raises(ValueError, match="duplicate"):
        select_architecture([{"block": 0, "name": "x", "delta_error": 0.0, "delta_time_ms": 0.0}] * 2, 0.0)


# --- timing -------------------------------------------------------------------------------
@pytest.mark.slow
def test_block_time_inside_the_model_tells_heavy_from_light(reference):
    spec = reference.config.cost_filter[7]  # res3d 8 -> 8 at 1/4
    heavy = build_candidate(reference, 7, dataclasses.replace(spec, kind="conv3d", mid_channels=64))
    ref_ms, heavy_ms = measure_delta_time(reference, 7, heavy, (128, 192), warmup=1, repeats=3)
    assert ref_ms > 0 and heavy_ms > ref_ms
    assert reference.cost_filter.blocks[7].spec == spec  # swapped back


@pytest.mark.slow
def test_paired_timing_records_the_spread_and_the_model_is_warmed_whole(reference):
    """Δtime comes with the quartiles of its paired differences; :func:`warm_up` runs
    exactly ``passes`` full forwards at the timing size (the whole filter, every block)
    and changes nothing in the model."""
    from train.search import time_pairs, warm_up

    spec = reference.config.cost_filter[7]
    heavy = build_candidate(reference, 7, dataclasses.replace(spec, kind="conv3d", mid_channels=64))
    timing = time_pairs(reference, 7, heavy, (128, 192), warmup=1, repeats=5)
    assert timing.pairs == 5 and timing.delta_q25_ms <= timing.delta_q75_ms
    assert timing.delta_q25_ms > 0  # the heavy block is slower in most pairs, not only in the medians
    record = timing.as_dict()
    assert record["block_ms"] - record["reference_block_ms"] == pytest.approx(timing.delta_ms)
    seen = []
    hooks = [b.register_forward_pre_hook(lambda m, a, i=i: seen.append((i, tuple(a[0].shape[-2:]))))
             for i, b in enumerate(reference.cost_filter.blocks)]
    before = {k: v.clone() for k, v in reference.state_dict().items()}
    try:
        warm_up(reference, (64, 96), passes=3)
    finally:
        for h in hooks:
            h.remove()
    assert [i for i, _ in seen] == list(range(len(reference.cost_filter.blocks))) * 3
    assert seen[0][1] == (16, 24)  # the first block at 1/4 of the timing size
    assert all(torch.equal(v, reference.state_dict()[k]) for k, v in before.items())


# --- resumability and the whole search ------------------------------------------------------
@pytest.mark.slow
def test_finished_candidate_is_never_retrained(reference, reference_dir, tmp_path):
    data = save_batches(stereo_batches(2, seed=1), tmp_path / "train.safetensors")
    assert batches_fingerprint(load_batches(data)) == batches_fingerprint(stereo_batches(2, seed=1))
    spec = dataclasses.replace(reference.config.cost_filter[3], kind="apc", disp_kernel=3, mid_channels=0)
    task = {"reference": str(reference_dir), "reference_sha256": file_sha256(reference_dir / WEIGHTS_FILE),
            "data": str(data), "data_sha256": "x", "block": 3, "spec": dataclasses.asdict(spec),
            "out_dir": str(tmp_path / "cand"), "steps": 3, "lr": 1e-3, "device": "cpu", "seed": 0, "threads": 0}
    first = run_candidate_task(task)
    assert first["trained_now"] and first["name"] == "apc-d3"
    mtime = (tmp_path / "cand" / "block.safetensors").stat().st_mtime_ns
    second = run_candidate_task({**task, "steps": 50})
    assert not second["trained_now"] and second["steps"] == 3
    assert (tmp_path / "cand" / "block.safetensors").stat().st_mtime_ns == mtime
    with pytest.raises(RuntimeError, match="another reference"):
        run_candidate_task({**task, "reference_sha256": "other"})


@pytest.mark.slow
def test_search_command_end_to_end_and_resume(reference, reference_dir, tmp_path):
    """``sde train search`` on curated shards (2 worker processes), then a resume."""
    import typer
    from train_shards import plane_samples, write_shards
    from typer.testing import CliRunner

    from cli.train_search_cmd import search

    write_shards(tmp_path / "shards", plane_samples(4, 64, 96, 5), per_shard=2)
    only = {1: ["apc-d3"], 7: ["apc-d3"]}
    (tmp_path / "cands.json").write_text(json.dumps({"blocks": {str(b): only.get(b, []) for b in range(8)}}))
    app = typer.Typer()
    app.command("search")(search)
    app.command("noop")(lambda: None)  # two commands: the first argument names the command
    args = ["search", "--reference", str(reference_dir), "--shards", str(tmp_path / "shards"),
            "--out", str(tmp_path / "run"), "--budget-ms", "1e6", "--device", "cpu",
            "--candidates", str(tmp_path / "cands.json"), "--steps", "3", "--workers", "2", "--batch-size", "1",
            "--train-batches", "2", "--val-batches", "1", "--crop", "64", "96", "--time-size", "64", "96",
            "--warmup", "0", "--repeats", "1", "--allow-slower", "--json"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout[result.stdout.index("{"):])
    assert summary["candidates"] == 2 and summary["trained"] == 2 and summary["trained_now"] == 2
    import pyarrow.parquet as pq

    table = pq.read_table(tmp_path / "run" / "candidates.parquet").to_pylist()
    assert {"block", "name", "spec", "delta_error", "delta_time_ms", "train_loss"} <= set(table[0])
    assert sum(r["status"] == "reference" for r in table) == 8 and sum(r["status"] == "trained" for r in table) == 2
    assert sum(bool(r["chosen"]) for r in table) == 8  # one per block
    timed = [r for r in table if r["status"] == "trained"]
    assert all(r["pairs"] == 1 and r["delta_time_q25_ms"] <= r["delta_time_q75_ms"] for r in timed)
    # The chosen architecture (no effective time limit: least error) is the assembled checkpoint.
    searched = load_student(tmp_path / "run" / "searched")
    arch = json.loads((tmp_path / "run" / "architecture.json").read_text())
    for block, name in arch["choice"].items():
        spec = searched.config.cost_filter[int(block)]
        assert (name == REFERENCE and spec == reference.config.cost_filter[int(block)]) or candidate_name(spec) == name
    assert StudentConfig.from_dict(arch["config"]) == searched.config
    # Resume: nothing is retrained.
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 0, again.output
    assert json.loads(again.stdout[again.stdout.index("{"):])["trained_now"] == 0
    # Other data in the same run is refused; an impossible budget names the minimum.
    settings = SearchSettings(steps=3, time_size=(64, 96), warmup=0, repeats=1, require_faster=False)
    restriction = {"blocks": {b: only.get(b, []) for b in range(8)}}
    with pytest.raises(RuntimeError, match="other train data"):
        run_search(reference_dir, tmp_path / "run", stereo_batches(2, seed=9), None, settings, restriction)
    with pytest.raises(InfeasibleBudget, match="fastest combination"):
        run_search(reference_dir, tmp_path / "run", None, None, dataclasses.replace(settings, budget_ms=-1e6),
                   restriction)
    bad = CliRunner().invoke(app, [*args[:-1], "--budget-ms", "-1e6"])
    assert bad.exit_code == 2 and "fastest combination" in " ".join(bad.output.split())


@pytest.mark.slow
def test_tight_budget_assembles_the_trained_candidate_weights(reference, reference_dir, tmp_path):
    """A budget below zero that the reference (Δtime 0) cannot meet: the assembled model
    carries the chosen candidate's trained weights, tensor for tensor, and the Pareto PNG."""
    from safetensors.torch import load_file

    restriction = {"blocks": {b: (["excite"] if b == 7 else []) for b in range(8)}}  # excite vs res3d at 1/4
    settings = SearchSettings(steps=3, time_size=(64, 96), warmup=1, repeats=5)
    train, val = stereo_batches(2, seed=3), stereo_batches(1, seed=4)
    table = run_search(reference_dir, tmp_path / "run", train, val, settings, restriction)
    row = next(r for r in table["rows"] if r["name"] == "excite")
    assert row["status"] == "trained" and row["delta_time_ms"] < 0  # faster than the block it replaces
    budget = row["delta_time_ms"] / 2
    summary = run_search(reference_dir, tmp_path / "run", None, None,
                         dataclasses.replace(settings, budget_ms=budget), restriction)
    assert summary["trained_now"] == 0 and summary["chosen"]["delta_time_ms"] <= budget < 0
    searched = load_student(summary["checkpoint"])
    assert searched.config.cost_filter[7].kind == "excite"
    assert searched.config.cost_filter[:7] == reference.config.cost_filter[:7]
    trained = load_file(str(tmp_path / "run" / "candidates" / "07_excite" / "block.safetensors"))
    mine = searched.cost_filter.blocks[7].state_dict()
    assert trained.keys() == mine.keys() and all(torch.equal(trained[k], mine[k]) for k in trained)
    untrained = build_candidate(reference, 7, searched.config.cost_filter[7], 0).state_dict()
    assert any(not torch.equal(trained[k], untrained[k]) for k in trained if trained[k].is_floating_point())
    assert (tmp_path / "run" / "pareto.svg").stat().st_size > 1000


def _pooled_epe(model: StudentStereo, batches) -> float:
    """EPE (px) of ``model``'s final disparity over every valid pixel of ``batches``,
    computed here without the search's measurement code."""
    errors = []
    with torch.no_grad():
        for b in batches:
            pred = model.eval()(b["left"], b["right"]).disparity
            errors.append((pred - b["disparity"]).abs()[b["valid"]])
    return float(torch.cat(errors).mean())


@pytest.mark.slow
def test_knapsack_picks_the_candidate_whose_error_is_really_lower(reference, reference_dir, tmp_path, monkeypatch):
    """Two trained candidates for block 7; the faster of the two is then wrecked (its
    stored weights replaced by noise) and re-measured. Each row's Δerror is the EPE of
    the reference with that block swapped in, recomputed here, minus the reference's;
    with no time limit the knapsack picks the block whose EPE really is lowest, never
    the wrecked one. Were Δerror not measured (all 0), the tie would go to the fastest:
    the wrecked candidate.

    Δtime is not what this test is about, and a loaded machine can reorder real timings
    of blocks this small: the blocks are "timed" by their parameter count instead, a
    deterministic stand-in that keeps the order the tie-break needs."""
    from safetensors.torch import load_file, save_file

    import train.search.run as search_run
    from train.search.measure import PairedTiming
    from train.search.store import MEASURE_FILE, load_candidate

    def timed_by_size(model, block_index, module, *args, **kwargs):
        size = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
        ref_ms = float(size(model.cost_filter.blocks[block_index]))
        cand_ms = float(size(module))
        return PairedTiming(ref_ms / 1e4, cand_ms / 1e4, (cand_ms - ref_ms) / 1e4, (cand_ms - ref_ms) / 1e4, 1)

    monkeypatch.setattr(search_run, "time_pairs", timed_by_size)

    restriction = {"blocks": {b: (["excite", "apc-d3"] if b == 7 else []) for b in range(8)}}
    settings = SearchSettings(steps=3, time_size=(64, 96), warmup=1, repeats=5, require_faster=False)
    train, val = stereo_batches(2, seed=3), stereo_batches(1, seed=4)
    table = run_search(reference_dir, tmp_path / "run", train, val, settings, restriction)
    cands = {r["name"]: r for r in table["rows"] if r["block"] == 7 and r["status"] == "trained"}
    assert set(cands) == {"excite", "apc-d3"}
    wrecked = min(cands, key=lambda n: cands[n]["delta_time_ms"])
    assert cands[wrecked]["delta_time_ms"] < 0  # faster than the reference block too: the tie-break's pick
    directory = tmp_path / "run" / "candidates" / f"07_{wrecked}"
    gen = torch.Generator().manual_seed(0)
    weights = load_file(str(directory / "block.safetensors"))
    save_file({k: (v.abs() + 1 if "running_var" in k else 3 * torch.randn(v.shape, generator=gen)).to(v.dtype)
               if v.is_floating_point() else v for k, v in weights.items()}, str(directory / "block.safetensors"))
    (directory / MEASURE_FILE).unlink()
    summary = run_search(reference_dir, tmp_path / "run", None, None,
                         dataclasses.replace(settings, budget_ms=1e6), restriction)
    assert summary["trained_now"] == 0

    real = {REFERENCE: _pooled_epe(reference, val)}
    for name in cands:
        spec, module = load_candidate(tmp_path / "run" / "candidates" / f"07_{name}", reference)
        model = copy.deepcopy(reference)
        model.replace_cost_block(7, spec)
        model.cost_filter.blocks[7].load_state_dict(module.state_dict())
        real[name] = _pooled_epe(model, val)
    rows = {r["name"]: r for r in summary["rows"] if r["block"] == 7}
    for name in cands:
        assert rows[name]["delta_error"] == pytest.approx(real[name] - real[REFERENCE], abs=1e-4), (name, real)
    assert real[wrecked] > real[REFERENCE] + 0.5, real  # the wrecking did wreck it
    assert summary["chosen"]["choice"]["7"] == min(real, key=real.get) != wrecked, (real, summary["chosen"])


@pytest.mark.slow
@pytest.mark.parametrize("device, message", [("gpu", "unknown device 'gpu'"), ("cuda:x", "unknown device")])
def test_search_and_prune_commands_reject_an_unknown_device(reference_dir, tmp_path, device, message):
    """``--device`` means what it means for ``sde train distill``; a typo is a usage error
    before any data is read, not a torch error deep in the run."""
    from typer.testing import CliRunner

    from cli.main import app

    for command in ("search", "prune"):
        result = CliRunner().invoke(app, ["train", command, "--reference", str(reference_dir), "--shards",
                                          str(tmp_path / "no-shards"), "--out", str(tmp_path / command),
                                          "--device", device])
        assert result.exit_code == 2, result.output
        assert message in " ".join(result.output.split()), result.output


def test_the_solver_s_stray_debug_line_is_dropped_and_nothing_else(tmp_path):
    """HiGHS writes a debugging line to fd 2 whatever its options say; the solve's other output is kept."""
    import subprocess
    import sys
    from pathlib import Path

    code = ("import os\nfrom train.search.knapsack import _HIGHS_CHATTER, _without_highs_chatter\n"
            "with _without_highs_chatter():\n"
            "    os.write(2, b'before\\n' + _HIGHS_CHATTER + b'\\n' + b'a real warning\\n')\n"
            "os.write(2, b'after\\n')\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 0, done.stderr
    assert done.stderr == b"before\na real warning\nafter\n"


@pytest.mark.parametrize("command", ["search", "prune"])
def test_search_and_prune_alone_refuse_torchrun(command, tmp_path, monkeypatch):
    """Under torchrun every rank would redo the whole command into the same OUT: refused, naming the recipe."""
    from typer.testing import CliRunner

    from cli.train_cmd import train_app

    monkeypatch.setenv("WORLD_SIZE", "2")
    result = CliRunner().invoke(train_app, [command, "--reference", str(tmp_path), "--shards", str(tmp_path),
                                            "--out", str(tmp_path / "o")])
    assert result.exit_code == 2 and "under torchrun use sde train recipe" in " ".join(result.output.split())
    assert not (tmp_path / "o").exists()
