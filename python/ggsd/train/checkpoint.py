"""Checkpoints: everything needed to resume a run exactly, written atomically, read safely.

``last.pt`` is rewritten after every epoch (a killed run resumes from it) and ``stage1.pt`` is kept
when stage 1 ends. A checkpoint holds the model, the EMA and frozen stage-1 copies (stage 2),
optimiser and scheduler states, RNG states, the epoch, the metric history and the resolved config
(TOML text). It is read with ``torch.load(weights_only=True)``: only tensors and plain Python
values, never code.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Union

import torch

from ggsd.errors import DataError
from ggsd.io import torch_save

FORMAT_VERSION = 1
LAST = "last.pt"


def stage1_path(output_dir: Union[str, Path]) -> Path:
    """``<output_dir>/checkpoints/stage1.pt``, the state when stage 1 completed."""
    return Path(output_dir) / "checkpoints" / "stage1.pt"


def last_path(output_dir: Union[str, Path]) -> Path:
    """``<output_dir>/checkpoints/last.pt``, the newest complete checkpoint."""
    return Path(output_dir) / "checkpoints" / LAST


def rng_state() -> dict[str, Any]:
    """Torch CPU (and CUDA) generator states."""
    state: dict[str, Any] = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restores :func:`rng_state`."""
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(path: Union[str, Path], state: dict[str, Any]) -> Path:
    """Writes ``state`` (plus the format version) atomically; returns the path."""
    torch_save({"format_version": FORMAT_VERSION, **state}, path)
    return Path(path)


def load_checkpoint(path: Union[str, Path], map_location: Any = "cpu") -> dict[str, Any]:
    """Reads a checkpoint with ``weights_only=True``.

    Raises:
        DataError: missing, unreadable or not a ggsd checkpoint (the message names the file).
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such checkpoint")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # torch raises UnpicklingError, RuntimeError, EOFError…
        raise DataError(f"{path}: not a loadable checkpoint ({err})") from err
    if not isinstance(state, dict) or "model" not in state:
        raise DataError(f"{path}: not a ggsd checkpoint (no 'model' entry)")
    if state.get("format_version", 0) > FORMAT_VERSION:
        raise DataError(f"{path}: written by a newer ggsd (format {state['format_version']})")
    return state


def load_model(
    path: Union[str, Path], *, device: Any = "cpu", weights: str = "model"
) -> tuple[torch.nn.Module, Any]:
    """Rebuilds a trained network from a checkpoint (its own config says which architecture).

    Args:
        path: a checkpoint written by ``ggsd train``.
        device: where the model goes.
        weights: ``"model"`` (the online network) or ``"ema"`` (its EMA copy, stage 2).

    Returns:
        ``(model in eval mode, config)``.
    """
    from ggsd.builders import build_model
    from ggsd.config import config_from_dict, tomllib

    state = load_checkpoint(path, map_location="cpu")
    if weights not in ("model", "ema"):
        raise ValueError(f'weights must be "model" or "ema", got {weights!r}')
    if state.get(weights) is None:
        raise DataError(f"{path}: has no {weights!r} weights (EMA exists only after stage 1)")
    config = config_from_dict(tomllib.loads(state["config"]))
    model = build_model(config)
    model.load_state_dict(state[weights])
    return model.to(device).eval(), config
