"""Checkpoints: everything needed to resume a run exactly, written atomically, read safely.

``last.pt`` is rewritten after every epoch (a killed run resumes from it) and ``stage1.pt`` is kept
when stage 1 ends. A checkpoint holds the model, the EMA and frozen stage-1 copies (stage 2),
optimiser and scheduler states, RNG states, the epoch, the metric history and the resolved config
(TOML text). It is read with ``torch.load(weights_only=True)``: only tensors and plain Python
values, never code.

Integrity: ``torch.load`` checks no CRC, so a checkpoint with damaged bytes loads as wrong
weights. Format 2 stores the SHA-256 of the whole payload inside the file
(:func:`ggsd.io.torch_save` with ``checksum=True``; inside, so that copying the file keeps it)
and :func:`load_checkpoint` refuses a file whose content does not match it. A checkpoint whose
weights are not all finite is never written (:func:`save_checkpoint` refuses it), so a diverged
run cannot overwrite the last good ``last.pt``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional, Union

import torch

from ggsd.errors import DataError, TrainingError
from ggsd.io import torch_save, verify_checksum

#: 1: no checksum; 2: the payload's SHA-256 under ``ggsd.io.CHECKSUM_KEY``.
FORMAT_VERSION = 2
#: The entries a training checkpoint (one with an ``epoch``) needs to resume.
RESUME_ENTRIES = ("model", "optimizer", "scheduler", "rng", "history", "config")
#: The entries holding network weights, checked for finiteness before every save.
WEIGHT_ENTRIES = ("model", "ema", "frozen")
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
    """Restores :func:`rng_state`.

    The states may have been loaded onto a GPU (``map_location="cuda"``): torch takes them as
    CPU byte tensors only, so they are moved back first.

    Raises:
        DataError: ``state`` is not an RNG state of :func:`rng_state`.
    """
    if not isinstance(state, dict) or not isinstance(state.get("torch"), torch.Tensor):
        raise DataError("the checkpoint's 'rng' entry is not an RNG state")
    torch.set_rng_state(state["torch"].cpu())
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])


def first_non_finite(state_dict: dict[str, Any]) -> Optional[tuple[str, int, int]]:
    """``(name, non-finite count, numel)`` of the first floating tensor with a NaN/inf, or None."""
    for name, value in state_dict.items():
        if isinstance(value, torch.Tensor) and value.is_floating_point():
            bad = int((~torch.isfinite(value)).sum())
            if bad:
                return name, bad, value.numel()
    return None


def check_finite_weights(state: dict[str, Any], what: str = "checkpoint") -> None:
    """Raises :class:`TrainingError` if a weight entry of ``state`` holds a NaN or inf.

    Args:
        state: a checkpoint dict (its ``model``, ``ema`` and ``frozen`` state dicts are checked).
        what: how the message names the state (e.g. the checkpoint path).
    """
    for entry in WEIGHT_ENTRIES:
        weights = state.get(entry)
        if isinstance(weights, dict):
            found = first_non_finite(weights)
            if found is not None:
                name, bad, total = found
                raise TrainingError(
                    f"{what}: {entry} weights are not finite ({name}: {bad} of {total} values "
                    "NaN/inf); the run diverged (lower train.lr, check the data)"
                )


def save_checkpoint(path: Union[str, Path], state: dict[str, Any]) -> Path:
    """Writes ``state`` (plus the format version and a checksum) atomically; returns the path.

    Raises:
        TrainingError: a weight entry holds a NaN or inf; nothing is written, so the file keeps
            its last good content.
    """
    check_finite_weights(state, f"refusing to write {path}")
    return torch_save({"format_version": FORMAT_VERSION, **state}, path, checksum=True)


def load_checkpoint(path: Union[str, Path], map_location: Any = "cpu") -> dict[str, Any]:
    """Reads a checkpoint with ``weights_only=True``.

    Raises:
        DataError: missing, unreadable, damaged (checksum mismatch, zip CRC error) or not a ggsd
            checkpoint; the message names the file.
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
    version = state.get("format_version", 0)
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise DataError(f"{path}: written by a newer ggsd (format {version!r})")
    state = verify_checksum(state, path, required=version >= 2)
    missing = [key for key in RESUME_ENTRIES if key not in state]
    if missing and state.get("epoch") is not None:
        # A training checkpoint (it has an epoch) must resume: name what it lacks here rather
        # than as a KeyError inside the training loop.
        raise DataError(f"{path}: incomplete training checkpoint, missing {missing}")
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

    state = load_checkpoint(path, map_location="cpu")
    if weights not in ("model", "ema"):
        raise ValueError(f'weights must be "model" or "ema", got {weights!r}')
    if state.get(weights) is None:
        raise DataError(f"{path}: has no {weights!r} weights (EMA exists only after stage 1)")
    config = checkpoint_config(state, path)
    model = build_model(config)
    saved = state[weights]
    where = f"{path}: its {weights!r} weights do not fit the {config.model.backbone} its config"
    if not isinstance(saved, dict):
        raise DataError(f"{where} describes (not a state dict)")
    expected = set(model.state_dict())
    missing = sorted(expected - set(saved))
    unexpected = sorted(set(saved) - expected)
    if missing or unexpected:
        raise DataError(
            f"{where} describes: {len(missing)} missing entries {missing[:3]}, "
            f"{len(unexpected)} unexpected {unexpected[:3]}"
        )
    try:
        model.load_state_dict(saved)
    except (RuntimeError, KeyError, TypeError) as err:
        lines = [line.strip() for line in str(err).strip().splitlines() if line.strip()]
        raise DataError(f"{where} describes: {' '.join(lines[:2])[:300]}") from None
    return model.to(device).eval(), config


def checkpoint_config(state: dict[str, Any], path: Union[str, Path]) -> Any:
    """The :class:`ggsd.config.Config` stored in a loaded checkpoint.

    Raises:
        DataError: the stored config is missing, not TOML, or not a valid config (naming the
            file and the problem).
    """
    from ggsd.config import config_from_dict, tomllib
    from ggsd.errors import ConfigError

    text = state.get("config")
    if not isinstance(text, str):
        raise DataError(f"{path}: has no stored config (a 'config' TOML string)")
    try:
        return config_from_dict(tomllib.loads(text))
    except tomllib.TOMLDecodeError as err:
        raise DataError(f"{path}: its stored config is not valid TOML: {err}") from None
    except ConfigError as err:
        raise DataError(f"{path}: its stored config is invalid: {err}") from None
