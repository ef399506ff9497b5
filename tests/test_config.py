"""Config loading: defaults, overrides, unknown keys, round trip."""

from __future__ import annotations

import dataclasses
import typing
import warnings
from pathlib import Path

import pytest

from ggsd.config import Config, load_config, parse_override, save_config, tomllib
from ggsd.errors import ConfigError


def test_defaults_follow_the_paper():
    c = load_config()
    assert c.train.lr == 1e-4 and c.train.batch_size == 8 and c.train.temperature == 0.01
    assert c.train.stage1_epochs == 70 and c.train.stage2_epochs == 30
    assert c.data.voxel_size == 0.02 and c.text.template == "a {} in a scene"


def test_overrides_parse_as_toml():
    c = load_config(None, ["train.lr=1e-3", "train.voting=false", "experiment.device=cuda"])
    assert c.train.lr == 1e-3 and c.train.voting is False and c.experiment.device == "cuda"
    assert parse_override("text.model=ViT-B/32") == ("text.model", "ViT-B/32")


@pytest.mark.parametrize(
    ("override", "match"),
    [
        ("train.lrr=1", r"unknown key\(s\) lrr in \[train\]; valid keys: stage1_epochs"),
        ("bogus.x=1", "unknown key"),
        ("train.lr=-1", "train.lr must be > 0"),
        ("train.batch_size=2.5", "train.batch_size must be an integer"),
        ("train.supervision=student", "must be one of ema, frozen, teacher"),
        ("train.ema_momentum=1.0", "ema_momentum"),
        ("train.lr_decay_fraction=0", r"lr_decay_fraction must be in \(0, 1\]"),
        ("train.lr_schedule=cosine", "must be one of constant, poly, poly_per_stage"),
        ("noequals", "section.key=value"),
        # issue #17: every float option finite and in its range
        ("train.lr=inf", "train.lr must be a finite number, got inf"),
        ("train.lr=nan", "train.lr must be a finite number, got nan"),
        ("train.temperature=-inf", "train.temperature must be a finite number"),
        ("data.voxel_size=nan", "data.voxel_size must be a finite number"),
        ("train.ema_momentum=nan", "train.ema_momentum must be a finite number"),
        ("train.weight_decay=-0.1", "train.weight_decay must be >= 0"),
        ("train.weight_superpoint=-1", "train.weight_superpoint must be >= 0"),
        ("data.augment.color_jitter=-0.05", "data.augment.color_jitter must be >= 0"),
        ("data.augment.scale_min=0", "data.augment.scale_min must be > 0"),
        ("data.num_workers=-1", "data.num_workers must be >= 0"),
        ("model.out_channels=0", "model.out_channels must be > 0"),
        ("train.chunk_points=-5", "train.chunk_points must be >= 0"),
        ("train.stage2_epochs=-1", "train.stage2_epochs must be >= 0"),
    ],
)
def test_bad_values(override, match):
    with pytest.raises(ConfigError, match=match):
        load_config(None, [override])


def test_round_trip(tmp_path):
    c = load_config(None, ["data.root=/some where", "train.superpoint_loss=false"])
    save_config(c, tmp_path / "config.toml")
    assert load_config(tmp_path / "config.toml") == c
    assert isinstance(c, Config)


def test_file_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[train]\nlr = [")
    with pytest.raises(ConfigError, match=r"bad\.toml"):
        load_config(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")


ROOT = Path(__file__).resolve().parents[1]
#: Every TOML the project ships (configs/ links the synthetic ones to the package's copies).
SHIPPED = sorted(
    {p.resolve() for p in (*ROOT.glob("configs/*.toml"), *ROOT.glob("python/ggsd/configs/*.toml"))}
)
#: Shipped configs that still lack keys, each with why. Keep it short: complete the file instead.
INCOMPLETE: dict[str, str] = {}


def dotted_fields(cls: type, prefix: str = "") -> set[str]:
    """``section.key`` of every leaf field of a config dataclass."""
    out: set[str] = set()
    for name, kind in typing.get_type_hints(cls).items():
        path = f"{prefix}{name}"
        is_table = isinstance(kind, type) and dataclasses.is_dataclass(kind)
        out |= dotted_fields(kind, f"{path}.") if is_table else {path}
    return out


def dotted_keys(table: dict, prefix: str = "") -> set[str]:
    """``section.key`` of every leaf value of a TOML table."""
    out: set[str] = set()
    for name, value in table.items():
        path = f"{prefix}{name}"
        out |= dotted_keys(value, f"{path}.") if isinstance(value, dict) else {path}
    return out


def test_shipped_configs_are_found():
    names = {p.name for p in SHIPPED}
    assert {"scannet_lseg.toml", "matterport_lseg.toml", "nuscenes_openseg.toml"} <= names
    assert set(INCOMPLETE) <= names


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_config_is_complete_and_loads(path: Path):
    # STYLE.md: one TOML file per experiment, complete, no inheritance.
    keys = dotted_keys(tomllib.loads(path.read_text(encoding="utf-8")))
    fields = dotted_fields(Config)
    assert not keys - fields, f"{path.name}: unknown keys {sorted(keys - fields)}"
    missing = sorted(fields - keys)
    if path.name in INCOMPLETE:
        assert missing, f"{path.name} is complete now: remove it from INCOMPLETE"
    else:
        assert not missing, f"{path.name}: missing keys {missing}"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_config(path)


def test_retired_key_is_ignored_with_a_warning():
    assert "train.log_every" not in dotted_fields(Config)
    with pytest.warns(UserWarning, match=r"ignored train\.log_every: no longer an option"):
        c = load_config(None, ["train.log_every=10"])
    assert c == load_config()
