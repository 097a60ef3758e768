"""Student checkpoints: a directory with the config and the weights, never a pickled module.

    RUN/ckpt/
      config.json            StudentConfig.to_json() (versioned)
      model.safetensors      state dict
      training_state.pt      optional: optimizer, scheduler, step, RNG... (torch.save,
                             read back with weights_only=True)

A searched or pruned model is rebuilt from its own config.json like any other.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from .config import StudentConfig
from .model import StudentStereo

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
TRAINING_STATE_FILE = "training_state.pt"


class CheckpointError(ValueError):
    """A checkpoint that exists but cannot be used as it is."""


def save_student(model: StudentStereo, path: str | Path, training_state: dict[str, Any] | None = None) -> Path:
    """Write ``config.json`` + ``model.safetensors`` (+ ``training_state.pt``) under ``path``."""
    from safetensors.torch import save_file  # optional extra: imported where a checkpoint is written

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    # Weights first, config last: a directory with config.json is complete.
    save_file(state, str(path / WEIGHTS_FILE), metadata={"format": "stereo-data-engine/student"})
    if training_state is not None:
        torch.save(training_state, path / TRAINING_STATE_FILE)
    (path / CONFIG_FILE).write_text(model.config.to_json() + "\n")
    return path


def load_config(path: str | Path) -> StudentConfig:
    file = Path(path) / CONFIG_FILE
    if not file.is_file():
        raise FileNotFoundError(f"not a student checkpoint: {file} is missing")
    try:
        return StudentConfig.from_json(file.read_text())
    except ValueError as err:
        raise CheckpointError(f"{file}: {err}") from None


def load_student(path: str | Path, map_location: str | torch.device = "cpu") -> StudentStereo:
    """Rebuild the model from ``config.json`` and load its weights (strict): a
    :class:`CheckpointError` lists every missing, unexpected and mis-shaped tensor
    with its shape (the first ten of each)."""
    from safetensors.torch import load_file  # optional extra: imported where a checkpoint is read

    path = Path(path)
    config = load_config(path)
    weights = path / WEIGHTS_FILE
    if not weights.is_file():
        raise FileNotFoundError(f"student checkpoint {path} has no {WEIGHTS_FILE}")
    state = load_file(str(weights))  # on the CPU; moved with the model below
    model = StudentStereo(config)
    expected = model.state_dict()
    missing = sorted(f"{k} {tuple(expected[k].shape)}" for k in set(expected) - set(state))
    unexpected = sorted(f"{k} {tuple(state[k].shape)}" for k in set(state) - set(expected))
    wrong = sorted(f"{k}: file {tuple(state[k].shape)} vs config {tuple(v.shape)}"
                   for k, v in expected.items() if k in state and state[k].shape != v.shape)
    if missing or unexpected or wrong:
        raise CheckpointError(
            f"{weights} does not match {path / CONFIG_FILE}: "
            f"missing {_few(missing)}, unexpected {_few(unexpected)}, shape mismatch {_few(wrong)}"
        )
    model.load_state_dict(state)
    return model.to(map_location)


def load_training_state(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    file = Path(path) / TRAINING_STATE_FILE
    if not file.is_file():
        raise FileNotFoundError(f"no training state in {path} ({TRAINING_STATE_FILE} is missing)")
    return torch.load(file, map_location=map_location, weights_only=True)


def _few(items: list[str], n: int = 10) -> str:
    return json.dumps(items[:n]) + (f" (+{len(items) - n} more)" if len(items) > n else "")
