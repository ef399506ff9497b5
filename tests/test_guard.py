"""The training guard: diverged runs stop with a clear error, AMP's skipped steps are counted."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from ggsd import losses
from ggsd.cli import main
from ggsd.errors import TrainingError
from ggsd.train.guard import MAX_CONSECUTIVE_SKIPPED, StepGuard
from tiny_dataset import make_tiny_dataset, tiny_overrides


def test_non_finite_loss_without_amp_stops_naming_epoch_step_and_scenes() -> None:
    guard = StepGuard(3, amp=False)
    assert guard.check_loss(torch.tensor(0.5), ["a", "b"]) == 0.5
    with pytest.raises(TrainingError, match=r"loss is nan at epoch 3, step 2 \(scenes c, d\)"):
        guard.check_loss(torch.tensor(float("nan")), ["c", "d"])


def _amp_step(model, optimizer, scaler, guard, bad: bool) -> bool:
    loss = model(torch.ones(1, 2)).sum() * (float("inf") if bad else 1.0)
    guard.check_loss(loss, ["room"])
    scale = scaler.get_scale()
    optimizer.zero_grad()
    scaler.scale(loss).backward()
    scaler.step(optimizer)
    scaler.update()
    return guard.check_amp_step(scale, scaler.get_scale(), ["room"])


def test_amp_skipped_steps_are_counted_and_only_a_long_run_of_them_stops() -> None:
    model = torch.nn.Linear(2, 1)
    optimizer = torch.optim.SGD(model.parameters(), lr=0.1)
    scaler = torch.amp.GradScaler("cpu")
    guard = StepGuard(1, amp=True)
    pattern = [True, True, False] * 10 + [True] * (MAX_CONSECUTIVE_SKIPPED - 1)
    applied = [_amp_step(model, optimizer, scaler, guard, bad) for bad in pattern]
    assert applied == [not bad for bad in pattern]
    assert guard.skipped == sum(pattern) and not guard.counts()
    assert all(torch.isfinite(p).all() for p in model.parameters())
    with pytest.raises(
        TrainingError, match=rf"{MAX_CONSECUTIVE_SKIPPED} mixed-precision steps in a row"
    ):
        _amp_step(model, optimizer, scaler, guard, True)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_tiny_dataset(tmp_path_factory.mktemp("tiny"), train=4, val=1, points=1500)


def test_run_whose_loss_becomes_nan_stops_and_keeps_its_checkpoint(
    tiny: Path, tmp_path: Path, monkeypatch, capsys
) -> None:
    out = tmp_path / "run"
    original = losses.pixel_point_loss
    calls = []

    def nan_from_step_3(*args, **kwargs):  # 4 scenes, batch 2: epoch 2 starts at step 3
        calls.append(1)
        value = original(*args, **kwargs)
        return value * float("nan") if len(calls) >= 3 else value

    monkeypatch.setattr(losses, "pixel_point_loss", nan_from_step_3)
    overrides = [*tiny_overrides(tiny, out), "train.stage1_epochs=2", "train.stage2_epochs=0"]
    argv = ["train", "--no-eval", "--quiet"] + [a for o in overrides for a in ("--set", o)]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "training diverged: the loss is nan at epoch 2, step 1 (scenes room" in err
    saved = torch.load(out / "checkpoints" / "last.pt", weights_only=True)
    assert saved["epoch"] == 1  # the good epoch-1 checkpoint is kept


def test_cli_train_refuses_an_infinite_lr(capsys) -> None:
    # It used to train to 8 million non-finite parameters and exit 0.
    assert main(["train", "--quiet", "--set", "train.lr=inf"]) == 1
    assert "train.lr must be a finite number, got inf" in capsys.readouterr().err
