"""Trained candidates on disk: ``RUN/candidates/<block>_<name>/`` with weights, then ``spec.json`` as the done marker."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from safetensors.torch import load_file, save_file
from torch import nn

from stereo_data_engine.student.config import BlockSpec
from stereo_data_engine.student.cost_filter import build_block
from stereo_data_engine.student.model import StudentStereo

from .space import Candidate, candidate_name

BLOCK_WEIGHTS = "block.safetensors"
SPEC_FILE = "spec.json"
MEASURE_FILE = "measure.json"


def candidate_dir(run: str | Path, candidate: Candidate) -> Path:
    return Path(run) / "candidates" / candidate.key


def read_candidate_record(directory: str | Path) -> dict | None:
    """The finished candidate's ``spec.json`` (None if the candidate is not finished)."""
    file = Path(directory) / SPEC_FILE
    if not file.is_file() or not (Path(directory) / BLOCK_WEIGHTS).is_file():
        return None
    return json.loads(file.read_text())


def save_candidate(directory: str | Path, block: int, spec: BlockSpec, module: nn.Module, record: dict) -> Path:
    """``block.safetensors`` then ``spec.json`` (last: its presence marks the candidate done)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()}
    save_file(state, str(directory / BLOCK_WEIGHTS), metadata={"format": "stereo-data-engine/cost-block"})
    payload = {"block": block, "name": candidate_name(spec), "spec": dataclasses.asdict(spec), **record}
    tmp = directory / (SPEC_FILE + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2) + "\n")
    tmp.replace(directory / SPEC_FILE)
    return directory


def load_candidate(directory: str | Path, reference: StudentStereo) -> tuple[BlockSpec, nn.Module]:
    """Rebuild a saved candidate for ``reference``'s filter (strict load, on the reference's device)."""
    record = read_candidate_record(directory)
    if record is None:
        raise FileNotFoundError(f"{directory} is not a finished candidate ({SPEC_FILE} or {BLOCK_WEIGHTS} missing)")
    spec = BlockSpec(**record["spec"])
    level = reference.cost_filter.levels[record["block"]]
    module = build_block(spec, reference.cost_filter.guide_channels[level])
    module.load_state_dict(load_file(str(Path(directory) / BLOCK_WEIGHTS)))
    return spec, module.to(next(reference.parameters()).device).eval()
