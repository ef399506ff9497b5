"""Experiment configuration: TOML files loaded into frozen dataclasses.

One file per experiment in ``configs/``, complete, without inheritance. Unknown keys are rejected
with the valid ones listed; ``--set section.key=value`` overrides a value (parsed as TOML, so
``train.lr=1e-4``, ``data.root="/data"`` and ``train.superpoint_loss=false`` all work); the
resolved configuration is saved beside the checkpoints (``config.toml``) so a run can be
reproduced from its output folder alone.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import typing
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Sequence, Union

from ggsd.errors import ConfigError
from ggsd.io import atomic_write_text

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python < 3.11 only
    import tomli as tomllib


@dataclass(frozen=True)
class AugmentConfig:
    """Training augmentations (OpenScene's set). Off at evaluation unless ``eval.tta`` > 1."""

    rotate_z: bool = True  # uniform random rotation about the gravity axis
    flip: bool = True  # random mirror of x and/or y
    scale_min: float = 0.9
    scale_max: float = 1.1
    elastic: bool = True  # elastic distortion (indoor); OpenScene computes it and then drops it
    color_jitter: float = 0.05  # std of additive colour noise, colours in [0, 1]


@dataclass(frozen=True)
class DataConfig:
    """Where the data lives and how points become network input."""

    root: str = "data"
    dataset: str = "scannet"  # folder prefix: <root>/<dataset>_3d/<split>
    teacher: str = "lseg"  # fused features: <root>/<dataset>_multiview_<teacher>
    train_split: str = "train"
    val_split: str = "val"
    label_set: str = "scannet20"
    voxel_size: float = 0.02  # metres (paper: 2 cm indoors, 5 cm outdoors)
    input_features: str = "ones"  # "ones" (the baseline) or "color"
    superpoints: str = "vccs"  # "vccs" (indoor) or "outdoor" (RANSAC road + Euclidean clusters)
    num_workers: int = 2
    # How loader workers hand batches over: "shm" (shared memory, /dev/shm), "pipe" (bytes
    # through the worker's pipe: works in a container's 64 MB /dev/shm) or "auto".
    worker_transport: str = "auto"
    max_scenes: int = 0  # 0 = all; >0 caps the number of scenes per split (smoke runs)
    augment: AugmentConfig = field(default_factory=AugmentConfig)


@dataclass(frozen=True)
class ModelConfig:
    """The 3D student."""

    backbone: str = "MinkUNet18A"
    out_channels: int = 512  # teacher feature width: 512 LSeg, 768 OpenSeg


@dataclass(frozen=True)
class TextConfig:
    """Text embeddings of the prompts."""

    encoder: str = "clip"  # "clip" (local weights), "minilm" (offline, ships on PyPI), "file"
    model: str = "ViT-B/32"  # CLIP model: ViT-B/32 (LSeg, 512-d) or ViT-L/14@336 (OpenSeg, 768-d)
    weights: str = ""  # path to local CLIP weights, or an embeddings file for encoder = "file"
    template: str = "a {} in a scene"


@dataclass(frozen=True)
class TrainConfig:
    """The two-stage schedule, losses and optimisation (paper §3.5 and Table 4/5 switches)."""

    stage1_epochs: int = 70  # geometry guided distillation
    stage2_epochs: int = 30  # + geometry guided self-distillation
    batch_size: int = 8  # scenes per step (global, across DDP processes)
    lr: float = 1e-4
    # "constant" (paper: Adam 1e-4), "poly" (OpenScene, power 0.9, over the whole run) or
    # "poly_per_stage": constant, then the poly decay to 0 over the last lr_decay_fraction of
    # stage 1; stage 2 restarts at lr × stage2_lr_scale and decays over its last
    # stage2_lr_decay_fraction
    lr_schedule: str = "constant"
    lr_decay_fraction: float = 1.0
    stage2_lr_decay_fraction: float = 1.0
    weight_decay: float = 0.0
    superpoint_loss: bool = True  # L_sp (off: pixel-point distillation only, OpenScene)
    self_distillation: bool = True  # stage 2 L_sd (off: stage 2 continues L_d only)
    voting: bool = True  # superpoint majority vote of the pseudo-labels
    supervision: str = "ema"  # pseudo-label source: "ema", "frozen" (stage-1 model), "teacher" (2D)
    ema_momentum: float = 0.999  # EMA teacher: θ_ema ← m θ_ema + (1 − m) θ (paper: unstated)
    # Stage 2 starts with fresh Adam moments (paper: unstated). L_sd's gradients (logits / τ)
    # are ~100× stage 1's, and moments kept from stage 1 turn its first hundreds of steps into
    # updates of several × lr in one direction.
    stage2_fresh_optimizer: bool = True
    # Stage 2's lr = lr × this (paper: one lr, 1e-4). L_sd's logits / τ make every Adam step
    # follow the cross-entropy; a CPU-sized run that uses a higher stage-1 lr than the paper
    # needs the smaller stage-2 step back.
    stage2_lr_scale: float = 1.0
    temperature: float = 0.01  # τ of L_sd
    weight_pixel: float = 1.0
    weight_superpoint: float = 1.0
    weight_self_distillation: float = 1.0
    amp: bool = True  # mixed precision on CUDA (ignored on CPU)
    # Autocast dtype on CUDA: "bfloat16" (needs no loss scaling) or "float16" (GradScaler).
    amp_dtype: str = "bfloat16"
    chunk_points: int = 0  # >0: train on a random crop of at most this many points per scene
    eval_every: int = 0  # epochs between validations (0 = only at the end)


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation settings."""

    mode: str = "distill"  # "distill" (3D only, the paper's), "fusion" (2D fused), "ensemble"
    tta: int = 1  # >1: OpenScene's test-time augmentation (sum of logits over N passes)
    split: str = "val"
    # Fusion mode, points no view sees: "miss" counts them as wrong (OpenScene's evaluation,
    # mark_no_feature_to_unknown; the paper's "2D Fusion Projection" rows), "skip" scores only
    # the seen points.
    unseen: str = "miss"


@dataclass(frozen=True)
class ExperimentConfig:
    """Identity, output and reproducibility of a run."""

    name: str = "ggsd"
    output_dir: str = "runs/ggsd"
    seed: int = 0
    deterministic: bool = False  # torch.use_deterministic_algorithms + no cuDNN benchmark
    device: str = "auto"  # "auto", "cpu", "cuda", "cuda:1", …


@dataclass(frozen=True)
class Config:
    """A complete ggsd experiment."""

    experiment: ExperimentConfig = field(default_factory=ExperimentConfig)
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    text: TextConfig = field(default_factory=TextConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


_CHOICES: dict[str, tuple[str, ...]] = {
    "data.input_features": ("ones", "color"),
    "data.worker_transport": ("auto", "shm", "pipe"),
    "data.superpoints": ("vccs", "outdoor"),
    "text.encoder": ("clip", "minilm", "file"),
    "train.lr_schedule": ("constant", "poly", "poly_per_stage"),
    "train.supervision": ("ema", "frozen", "teacher"),
    "train.amp_dtype": ("bfloat16", "float16"),
    "eval.mode": ("distill", "fusion", "ensemble"),
    "eval.unseen": ("miss", "skip"),
}


def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _coerce(path: str, value: Any, kind: Any) -> Any:
    if isinstance(kind, type) and dataclasses.is_dataclass(kind):
        if not isinstance(value, dict):
            raise ConfigError(f"{path} must be a table, got {value!r}")
        return _build(kind, value, path)
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path} must be true or false, got {value!r}")
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path} must be an integer, got {value!r}")
        return value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{path} must be a finite number, got {value!r}")
        return float(value)
    if kind is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path} must be a string, got {value!r}")
        choices = _CHOICES.get(path)
        if choices and value not in choices:
            raise ConfigError(f"{path} must be one of {', '.join(choices)}; got {value!r}")
        return value
    raise ConfigError(f"{path}: unsupported type {kind}")  # pragma: no cover - schema bug


#: Keys that earlier versions accepted and that never did anything, per section: ignored with a
#: warning, so that the configs stored in older checkpoints and run folders still load.
_RETIRED: dict[str, tuple[str, ...]] = {"train": ("log_every",)}


def _build(cls: type, table: dict[str, Any], prefix: str = "") -> Any:
    types = _field_types(cls)
    retired = [name for name in _RETIRED.get(prefix, ()) if name in table]
    if retired:
        warnings.warn(
            f"ignored {', '.join(f'{prefix}.{name}' for name in retired)}: no longer an option "
            "(it was read nowhere); remove it from the config",
            UserWarning,
            stacklevel=2,
        )
        table = {k: v for k, v in table.items() if k not in retired}
    unknown = sorted(set(table) - set(types))
    if unknown:
        where = f"[{prefix}]" if prefix else "the top level"
        raise ConfigError(
            f"unknown key(s) {', '.join(unknown)} in {where}; valid keys: {', '.join(types)}"
        )
    values = {}
    for name, kind in types.items():
        path = f"{prefix}.{name}" if prefix else name
        if name in table:
            values[name] = _coerce(path, table[name], kind)
    config = cls(**values)
    _check_ranges(prefix, config)
    return config


#: Options that must be > 0 and options that must be >= 0, per section (floats are also finite,
#: checked by ``_coerce``).
_POSITIVE: dict[str, tuple[str, ...]] = {
    "data": ("voxel_size",),
    "data.augment": ("scale_min", "scale_max"),
    "model": ("out_channels",),
    "train": ("batch_size", "lr", "temperature", "stage2_lr_scale"),
    "eval": ("tta",),
}
_NON_NEGATIVE: dict[str, tuple[str, ...]] = {
    "data": ("num_workers", "max_scenes"),
    "data.augment": ("color_jitter",),
    "train": (
        "stage1_epochs",
        "stage2_epochs",
        "weight_decay",
        "weight_pixel",
        "weight_superpoint",
        "weight_self_distillation",
        "chunk_points",
        "eval_every",
    ),
}


def _check_ranges(prefix: str, config: Any) -> None:
    for name in _POSITIVE.get(prefix, ()):
        if getattr(config, name) <= 0:
            raise ConfigError(f"{prefix}.{name} must be > 0, got {getattr(config, name)}")
    for name in _NON_NEGATIVE.get(prefix, ()):
        if getattr(config, name) < 0:
            raise ConfigError(f"{prefix}.{name} must be >= 0, got {getattr(config, name)}")
    if prefix == "train":
        for name in ("lr_decay_fraction", "stage2_lr_decay_fraction"):
            if not 0.0 < getattr(config, name) <= 1.0:
                raise ConfigError(f"train.{name} must be in (0, 1], got {getattr(config, name)}")
        if not 0.0 <= config.ema_momentum < 1.0:
            raise ConfigError(f"train.ema_momentum must be in [0, 1), got {config.ema_momentum}")
    if prefix == "data" and config.augment.scale_min > config.augment.scale_max:
        raise ConfigError("data.augment.scale_min must be <= data.augment.scale_max")


def _set_nested(table: dict[str, Any], dotted: str, value: Any) -> None:
    keys = dotted.split(".")
    node = table
    for key in keys[:-1]:
        child = node.setdefault(key, {})
        if not isinstance(child, dict):
            raise ConfigError(f"--set {dotted}: {key} is not a table")
        node = child
    node[keys[-1]] = value


def parse_override(text: str) -> tuple[str, Any]:
    """``"train.lr=1e-4"`` → ``("train.lr", 1e-4)``; the value is TOML, bare words are strings."""
    if "=" not in text:
        raise ConfigError(f"--set expects section.key=value, got {text!r}")
    key, raw = (part.strip() for part in text.split("=", 1))
    if not key:
        raise ConfigError(f"--set expects section.key=value, got {text!r}")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw  # a bare word such as cuda or ViT-B/32
    return key, value


def config_from_dict(table: dict[str, Any], overrides: Sequence[str] = ()) -> Config:
    """A validated :class:`Config` from a nested dict plus ``--set`` style overrides."""
    merged = _deep_copy(table)
    for item in overrides:
        key, value = parse_override(item)
        _set_nested(merged, key, value)
    return _build(Config, merged)


def _deep_copy(table: dict[str, Any]) -> dict[str, Any]:
    return {k: _deep_copy(v) if isinstance(v, dict) else v for k, v in table.items()}


def load_config(path: Optional[Union[str, Path]] = None, overrides: Sequence[str] = ()) -> Config:
    """Loads a TOML file (or the defaults when ``path`` is None) and applies overrides.

    Raises:
        ConfigError: unreadable file, invalid TOML, unknown keys, wrong types or ranges.
    """
    table: dict[str, Any] = {}
    if path is not None:
        try:
            table = tomllib.loads(Path(path).read_text(encoding="utf-8"))
        except OSError as err:
            raise ConfigError(f"cannot read config {path}: {err}") from err
        except tomllib.TOMLDecodeError as err:
            raise ConfigError(f"invalid TOML in {path}: {err}") from err
    try:
        return config_from_dict(table, overrides)
    except ConfigError as err:
        where = f" ({path})" if path is not None else ""
        raise ConfigError(f"{err}{where}") from None


def config_to_dict(config: Any) -> dict[str, Any]:
    """The nested dict of a config dataclass."""
    return dataclasses.asdict(config)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        escaped = value.replace("\\", "\\\\").replace('"', '\\"')
        return f'"{escaped}"'
    raise ConfigError(f"cannot write {value!r} as TOML")  # pragma: no cover


def to_toml(config: Config) -> str:
    """TOML text that :func:`load_config` reads back to an equal config."""
    lines: list[str] = []

    def table(prefix: str, values: dict[str, Any]) -> None:
        scalars = {k: v for k, v in values.items() if not isinstance(v, dict)}
        if scalars:
            lines.append(f"[{prefix}]")
            lines.extend(f"{k} = {_toml_value(v)}" for k, v in scalars.items())
            lines.append("")
        for k, v in values.items():
            if isinstance(v, dict):
                table(f"{prefix}.{k}", v)

    for section, values in config_to_dict(config).items():
        table(section, values)
    return "\n".join(lines)


def save_config(config: Config, path: Union[str, Path]) -> None:
    """Writes the resolved config as TOML, atomically."""
    atomic_write_text(path, to_toml(config))
