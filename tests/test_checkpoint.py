"""Checkpoints: checksummed, damaged files refused, bad stored configs and weights named."""

from __future__ import annotations

import functools
from pathlib import Path

import pytest
import torch

from ggsd.builders import build_model
from ggsd.cli import main
from ggsd.config import load_config, to_toml
from ggsd.errors import DataError, TrainingError
from ggsd.io import CHECKSUM_KEY
from ggsd.train import checkpoint as ckpt

OVERRIDES = ["model.backbone=MinkUNet14A", "model.out_channels=16", "text.encoder=minilm"]


@functools.cache
def _model() -> torch.nn.Module:
    return build_model(load_config(None, OVERRIDES))


def _write(path: Path, **changes) -> Path:
    config = load_config(None, OVERRIDES)
    model = _model()
    state = {
        "epoch": 1,
        "model": model.state_dict(),
        "ema": model.state_dict(),
        "optimizer": {},
        "scheduler": {},
        "rng": ckpt.rng_state(),
        "history": [],
        "config": to_toml(config),
    }
    state.update(changes)
    return ckpt.save_checkpoint(path, state)


def _overwrite_middle(path: Path, size: int = 4096) -> None:
    data = bytearray(path.read_bytes())
    start = len(data) // 2 - size // 2
    data[start : start + size] = bytes(reversed(data[start : start + size]))  # 4 KiB of other bytes
    assert bytes(data) != path.read_bytes()
    path.write_bytes(bytes(data))


def test_round_trip_carries_a_checksum(tmp_path: Path) -> None:
    path = _write(tmp_path / "last.pt")
    raw = torch.load(path, weights_only=True)
    assert raw["format_version"] == ckpt.FORMAT_VERSION and len(raw[CHECKSUM_KEY]) == 64
    state = ckpt.load_checkpoint(path)
    assert CHECKSUM_KEY not in state and state["epoch"] == 1
    model, config = ckpt.load_model(path, weights="ema")
    assert config.model.backbone == "MinkUNet14A" and not model.training


def test_checkpoint_with_4_kib_overwritten_is_refused(tmp_path: Path) -> None:
    path = _write(tmp_path / "last.pt")
    _overwrite_middle(path)
    with pytest.raises(DataError, match=r"last\.pt: (checksum mismatch|not a loadable)"):
        ckpt.load_model(path, weights="ema")


def test_cli_predict_on_a_damaged_checkpoint_fails_naming_it(tmp_path: Path, capsys) -> None:
    from ggsd.render import write_ply
    from ggsd.synthetic.rooms import generate_indoor_scene

    path = _write(tmp_path / "last.pt")
    _overwrite_middle(path)
    scene = generate_indoor_scene(0, 500).to_scene()
    cloud = write_ply(tmp_path / "room.ply", scene.points, scene.colors)
    code = main(
        [
            "predict",
            "--checkpoint",
            str(path),
            "--weights",
            "ema",
            "--labels",
            "chair,table",
            str(cloud),
        ]
    )
    assert code == 1
    assert "last.pt" in capsys.readouterr().err
    assert not (tmp_path / "room_ggsd_labels.npy").exists()


def test_a_checksum_is_required_from_format_2(tmp_path: Path) -> None:
    path = _write(tmp_path / "last.pt")
    raw = torch.load(path, weights_only=True)
    del raw[CHECKSUM_KEY]
    torch.save(raw, path)
    with pytest.raises(DataError, match=r"last\.pt: has no ggsd_sha256 checksum"):
        ckpt.load_checkpoint(path)
    raw["format_version"] = 1  # older checkpoints had none
    torch.save(raw, path)
    assert ckpt.load_checkpoint(path)["epoch"] == 1


@pytest.mark.parametrize(
    ("config", "match"),
    [
        ("[model\nbackbone = ", r"last\.pt: its stored config is not valid TOML"),
        ("[model]\nwidth = 3\n", r"last\.pt: its stored config is invalid: unknown key"),
        (None, r"last\.pt: has no stored config"),
    ],
)
def test_bad_stored_config_names_the_file(tmp_path: Path, config, match: str) -> None:
    path = _write(tmp_path / "last.pt", config=config)
    with pytest.raises(DataError, match=match):
        ckpt.load_model(path)


def test_weights_that_do_not_fit_name_the_file(tmp_path: Path) -> None:
    state = _model().state_dict()
    missing = {k: v for i, (k, v) in enumerate(state.items()) if i != 3}
    path = _write(tmp_path / "a.pt", model=missing)
    with pytest.raises(
        DataError, match=r"a\.pt: its 'model' weights do not fit the MinkUNet14A.*1 missing"
    ):
        ckpt.load_model(path)
    name = next(k for k, v in state.items() if v.ndim >= 1 and v.is_floating_point())
    shape = state[name].shape
    resized = {**state, name: torch.zeros(shape[0] + 1, *shape[1:])}
    path = _write(tmp_path / "b.pt", model=resized)
    with pytest.raises(DataError, match=r"b\.pt: its 'model' weights do not fit.*size mismatch"):
        ckpt.load_model(path)


def test_non_finite_weights_are_never_written(tmp_path: Path) -> None:
    path = _write(tmp_path / "last.pt")
    good = path.read_bytes()
    state = _model().state_dict()
    name = next(iter(state))
    state[name] = state[name].clone().fill_(float("nan"))
    with pytest.raises(
        TrainingError, match=rf"refusing to write .*last\.pt.*ema weights are not finite \({name}"
    ):
        _write(path, ema=state)
    assert path.read_bytes() == good


def test_incomplete_training_checkpoint_names_what_it_lacks(tmp_path: Path) -> None:
    path = _write(tmp_path / "last.pt")
    raw = torch.load(path, weights_only=True)
    payload = {k: v for k, v in raw.items() if k not in (CHECKSUM_KEY, "format_version", "rng")}
    ckpt.save_checkpoint(path, payload)
    with pytest.raises(
        DataError, match=r"last\.pt: incomplete training checkpoint, missing \['rng'\]"
    ):
        ckpt.load_checkpoint(path)
    with pytest.raises(DataError, match="not an RNG state"):
        ckpt.set_rng_state({"cuda": []})
