"""The stage-2 EMA teacher: parameters and BatchNorm statistics are averaged, never copied."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from ggsd.train.ema import ModelEMA


def _net() -> nn.Module:
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(3, 4), nn.BatchNorm1d(4))


def test_parameters_and_running_statistics_follow_the_moving_average() -> None:
    model = _net()
    ema = ModelEMA(model, momentum=0.9)
    start = {k: v.clone() for k, v in ema.module.state_dict().items()}
    model.train()
    model(torch.randn(16, 3) * 5 + 2)  # moves the running statistics
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
    ema.update(model)
    online = model.state_dict()
    for name, value in ema.module.state_dict().items():
        if value.is_floating_point():
            expected = 0.9 * start[name] + 0.1 * online[name]
            torch.testing.assert_close(value, expected, msg=name)
            assert not torch.equal(value, online[name]), name
        else:  # num_batches_tracked
            assert torch.equal(value, online[name]), name


def test_ema_stays_in_eval_mode_and_rejects_bad_momentum() -> None:
    ema = ModelEMA(_net())
    ema.train()
    assert not ema.module.training
    assert not any(p.requires_grad for p in ema.module.parameters())
    with pytest.raises(ValueError, match="momentum"):
        ModelEMA(_net(), momentum=1.0)
