"""The training engine on a tiny synthetic dataset: it learns, resumes exactly, and N DDP
processes reproduce one process."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from ggsd.config import load_config, to_toml
from ggsd.errors import ConfigError
from ggsd.train.checkpoint import load_checkpoint
from ggsd.train.engine import train
from tiny_dataset import make_tiny_dataset, tiny_overrides


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_tiny_dataset(tmp_path_factory.mktemp("tiny"))


def _config(tiny: Path, out: Path, *extra: str):
    return load_config(None, [*tiny_overrides(tiny, out), *extra])


def _assert_same_weights(a: dict, b: dict, atol: float = 0.0, rtol: float = 0.0) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if atol == 0.0:
            assert torch.equal(a[key], b[key]), key
        else:
            torch.testing.assert_close(a[key].float(), b[key].float(), atol=atol, rtol=rtol)


def test_two_stage_run_learns_and_writes_outputs(tiny: Path, tmp_path: Path) -> None:
    config = _config(tiny, tmp_path / "run")
    result = train(config, progress=False)
    history = result.history
    assert [h["stage"] for h in history] == [1.0, 1.0, 2.0]
    assert history[1]["pixel"] < history[0]["pixel"]
    assert "self_distillation" in history[2] and "self_distillation" not in history[0]
    out = tmp_path / "run"
    assert (out / "config.toml").read_text() == to_toml(config)
    assert (out / "checkpoints" / "stage1.pt").is_file()
    assert len((out / "metrics.jsonl").read_text().splitlines()) == 3
    saved = load_checkpoint(result.checkpoint)
    assert saved["epoch"] == 3 and saved["ema"] is not None


class _Killed(RuntimeError):
    pass


@pytest.mark.parametrize("kill_after", [1, 2])
def test_killed_and_resumed_run_ends_with_identical_weights(
    tiny: Path, tmp_path: Path, kill_after: int
) -> None:
    reference = train(_config(tiny, tmp_path / "ref"), progress=False)

    def kill(epoch: int, _metrics: dict) -> None:
        if epoch == kill_after:
            raise _Killed

    config = _config(tiny, tmp_path / "killed")
    with pytest.raises(_Killed):
        train(config, progress=False, on_epoch_end=kill)
    assert load_checkpoint(tmp_path / "killed" / "checkpoints" / "last.pt")["epoch"] == kill_after
    resumed = train(config, resume=True, progress=False)
    a, b = load_checkpoint(reference.checkpoint), load_checkpoint(resumed.checkpoint)
    _assert_same_weights(a["model"], b["model"])
    _assert_same_weights(a["ema"], b["ema"])
    assert [h["loss"] for h in a["history"]] == [h["loss"] for h in b["history"]]


@pytest.mark.parametrize("switch", ["train.supervision=frozen", "train.supervision=teacher"])
def test_ablation_sources_run(tiny: Path, tmp_path: Path, switch: str) -> None:
    result = train(_config(tiny, tmp_path / "run", switch, "train.voting=false"), progress=False)
    assert result.history[-1]["self_distillation"] > 0


def test_batch_must_split_across_processes(tiny: Path, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("WORLD_SIZE", "3")
    with pytest.raises(ConfigError, match="divisible"):
        train(_config(tiny, tmp_path / "run"), progress=False)


@pytest.mark.slow  # torchrun, two processes
def test_ddp_two_processes_match_one(tiny: Path, tmp_path: Path) -> None:
    """torchrun with 2 gloo processes × 1 scene = 1 process × 2 scenes (same global batch).

    Bitwise equality is impossible: summing the same rows in another order (as the processes do)
    moves gradients by ~1e-2 relative in the deepest layers here — as much as swapping the two
    scenes within a single-process batch does. Adam turns that into weight differences of at
    most a few lr, so weights are compared at 10 × lr after the 6 steps and losses at 1e-3.
    """
    lr = 1e-4
    overrides = [
        a for o in [*tiny_overrides(tiny, tmp_path / "ddp"), f"train.lr={lr}"] for a in ("--set", o)
    ]
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node=2",
        "--standalone",
        "-m",
        "ggsd",
        "train",
        "--no-eval",
        "--quiet",
        *overrides,
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "GGSD_NUM_THREADS": "1"}
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    single = train(_config(tiny, tmp_path / "single", f"train.lr={lr}"), progress=False)
    a = load_checkpoint(single.checkpoint)
    b = load_checkpoint(tmp_path / "ddp" / "checkpoints" / "last.pt")
    # Parameters move by at most a few lr per step; BatchNorm running statistics integrate the
    # (slightly different) activations of every step, so they get a relative tolerance.
    params = {k: v for k, v in a["model"].items() if "running_" not in k}
    _assert_same_weights(params, {k: b["model"][k] for k in params}, atol=10 * lr)
    stats = {k: v for k, v in a["model"].items() if "running_" in k}
    _assert_same_weights(stats, {k: b["model"][k] for k in stats}, atol=1e-2, rtol=5e-2)
    assert len(a["history"]) == len(b["history"]) == 3
    for ha, hb in zip(a["history"], b["history"]):
        for term in ("pixel", "superpoint", "loss"):
            assert ha[term] == pytest.approx(hb[term], rel=1e-3), term


@pytest.mark.parametrize("fresh", [True, False])
def test_stage2_starts_with_fresh_adam_moments(tiny: Path, tmp_path: Path, fresh: bool) -> None:
    from ggsd.train.engine import TrainState, _begin_stage2

    config = _config(tiny, tmp_path / "run", f"train.stage2_fresh_optimizer={str(fresh).lower()}")
    model = torch.nn.Linear(3, 2)
    optimizer = torch.optim.Adam(model.parameters(), 1e-3)
    model(torch.ones(4, 3)).sum().backward()
    optimizer.step()
    state = TrainState(model, optimizer, torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: 1))
    # Later stage-2 epochs (and resumed ones) keep the moments they have.
    state.epoch = config.train.stage1_epochs + 1
    _begin_stage2(state, config)
    assert len(optimizer.state) == 2
    state.epoch = config.train.stage1_epochs
    _begin_stage2(state, config)
    assert len(optimizer.state) == (0 if fresh else 2)


def test_stage2_lr_scale_applies_from_the_first_stage2_step() -> None:
    from ggsd.train.engine import lr_lambda

    constant = lr_lambda("constant", 100, stage1_steps=60, stage2_scale=0.1)
    assert [constant(s) for s in (0, 59, 60, 99)] == [1.0, 1.0, 0.1, 0.1]
    poly = lr_lambda("poly", 100, stage1_steps=60, stage2_scale=0.5)
    assert poly(59) == pytest.approx((1 - 59 / 100) ** 0.9)
    assert poly(60) == pytest.approx(0.5 * (1 - 60 / 100) ** 0.9)
    assert lr_lambda("constant", 100)(99) == 1.0  # no stage-2 scale by default
    staged = lr_lambda("poly_per_stage", 100, stage1_steps=60, stage2_scale=0.5)
    assert staged(0) == 1.0
    assert staged(59) == pytest.approx((1 - 59 / 60) ** 0.9)
    assert staged(60) == 0.5  # restarts at stage 2
    assert staged(80) == pytest.approx(0.5 * (1 - 20 / 40) ** 0.9)
    # A stage-1-only run decays the same way over its stage 1.
    alone = lr_lambda("poly_per_stage", 60, stage1_steps=60)
    assert [alone(i) for i in range(60)] == [staged(i) for i in range(60)]
    assert alone(60) == 0.0  # the lr logged after the last step
    # Constant, then the decay over the last quarter of each stage.
    late = lr_lambda(
        "poly_per_stage", 100, stage1_steps=60, decay_fraction=0.25, stage2_decay_fraction=0.25
    )
    assert [late(i) for i in (0, 44, 45)] == [1.0, 1.0, 1.0]
    assert late(46) == pytest.approx((1 - 1 / 15) ** 0.9)
    assert late(59) == pytest.approx((1 - 14 / 15) ** 0.9)
    assert [late(i) for i in (60, 89, 90)] == [1.0, 1.0, 1.0]
    assert late(99) == pytest.approx((1 - 9 / 10) ** 0.9)
    mixed = lr_lambda("poly_per_stage", 100, stage1_steps=60, decay_fraction=0.25)
    assert mixed(45) == 1.0 and mixed(61) == pytest.approx((1 - 1 / 40) ** 0.9)


class _Asked(Exception):
    pass


def test_train_and_eval_embed_the_same_texts(tiny: Path, tmp_path: Path, monkeypatch) -> None:
    # Training used to embed the class names ("otherfurniture") and evaluation the prompt names
    # ("other"): a model trained against one text was scored against another.
    import ggsd.eval.evaluate as evaluate_module
    import ggsd.train.engine as engine_module
    from ggsd.builders import label_set

    asked: dict[str, list[str]] = {}

    def recorder(who: str):
        def record(config, names, **kwargs):
            asked[who] = list(names)
            raise _Asked

        return record

    monkeypatch.setattr(engine_module, "class_embeddings", recorder("train"))
    monkeypatch.setattr(evaluate_module, "class_embeddings", recorder("eval"))
    config = _config(tiny, tmp_path / "run")
    with pytest.raises(_Asked):
        train(config, progress=False)
    with pytest.raises(_Asked):
        evaluate_module.evaluate(None, config, mode="fusion", progress=False)
    assert asked["train"] == asked["eval"] == list(label_set(config).prompt_names)
    assert "other" in asked["train"] and "otherfurniture" not in asked["train"]
