"""``ggsd demo``'s run bookkeeping, fast: which runs a resumed demo keeps and which it retrains.

Training, evaluation, the data writer and the text encoder are replaced by recorders, so this
checks only :func:`ggsd.demo.run_demo`'s decisions; the slow test in ``test_eval_predict.py``
runs the same sequence with the real engine.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from types import SimpleNamespace

import pytest

import ggsd.synthetic.dataset
import ggsd.text
import ggsd.train.checkpoint
from ggsd import demo
from ggsd.config import to_toml

STAGE1 = ["pixel_point", "geometry_guided"]
STAGE2 = ["ggsd", "stage2_control"]


@pytest.fixture
def recorded(monkeypatch: pytest.MonkeyPatch) -> SimpleNamespace:
    calls = SimpleNamespace(trained=[], datasets=0)

    def train(config, resume: bool = False, progress: bool = False) -> None:
        # As the engine: a resumed run whose last checkpoint has all its epochs does nothing;
        # otherwise it trains and leaves the resolved config and a last checkpoint behind.
        out = Path(config.experiment.output_dir)
        last = demo.ckpt.last_path(out)
        epochs = config.train.stage1_epochs + config.train.stage2_epochs
        if resume and last.is_file() and json.loads(last.read_text())["epochs"] == epochs:
            return
        calls.trained.append(out.name)
        last.parent.mkdir(parents=True, exist_ok=True)
        (out / "config.toml").write_text(to_toml(config))
        last.write_text(json.dumps({"run": f"{out.name} {len(calls.trained)}", "epochs": epochs}))

    def write_dataset(root, encoder, **kw) -> SimpleNamespace:
        calls.datasets += 1
        Path(root).mkdir(parents=True, exist_ok=True)
        return SimpleNamespace(train=("a",) * kw["train_scenes"], val=("b",), coverage=0.9)

    def evaluate(model, config, **kw) -> SimpleNamespace:
        scores = SimpleNamespace(miou=0.5, macc=0.6)
        return SimpleNamespace(scores=scores, coverage=0.9 if kw.get("mode") == "fusion" else 1.0)

    monkeypatch.setattr(demo, "train", train)
    monkeypatch.setattr(demo, "evaluate", evaluate)
    monkeypatch.setattr(demo, "_pictures", lambda *a: ())
    monkeypatch.setattr(ggsd.synthetic.dataset, "write_synthetic_dataset", write_dataset)
    monkeypatch.setattr(ggsd.text, "MiniLMTextEncoder", lambda: None)
    monkeypatch.setattr(ggsd.train.checkpoint, "load_model", lambda path: (None, None))
    return calls


def test_resume_keeps_the_runs_of_the_same_config(tmp_path: Path, recorded) -> None:
    size = demo.SIZES["smoke"]

    def run(size: demo.DemoSize, resume: bool) -> list[str]:
        before = len(recorded.trained)
        demo.run_demo(tmp_path, size, progress=False, parallel=False, resume=resume)
        return recorded.trained[before:]

    assert run(size, resume=False) == STAGE1 + STAGE2
    assert recorded.datasets == 1
    assert run(size, resume=True) == []  # nothing retrained, the data reused
    # Another stage-2 length: the stage-1 rows are kept, the stage-2 runs start again from the
    # stage-1 model.
    longer = dataclasses.replace(size, stage2_epochs=size.stage2_epochs + 1)
    assert run(longer, resume=True) == STAGE2
    stage1 = demo.ckpt.last_path(tmp_path / "runs" / "geometry_guided").read_text()
    assert json.loads(stage1)["run"] == "geometry_guided 2"
    # Without resume every run trains afresh.
    assert run(longer, resume=False) == STAGE1 + STAGE2
    assert recorded.datasets == 1
    # Data of another size is written afresh, and no run of the old data is kept.
    more_val = dataclasses.replace(longer, val_scenes=size.val_scenes + 1)
    assert run(more_val, resume=True) == STAGE1 + STAGE2
    assert recorded.datasets == 2


def test_stage2_runs_start_from_the_stage1_checkpoint(
    tmp_path: Path, recorded, monkeypatch: pytest.MonkeyPatch
) -> None:
    demo.run_demo(tmp_path, demo.SIZES["smoke"], progress=False, parallel=False)
    copied = []
    real_train = demo.train

    def train(config, resume: bool = False, progress: bool = False) -> None:
        out = Path(config.experiment.output_dir)
        if out.name in STAGE2:
            copied.append((out.name, json.loads(demo.ckpt.last_path(out).read_text()), resume))
        real_train(config, resume=resume, progress=progress)

    monkeypatch.setattr(demo, "train", train)
    longer = dataclasses.replace(demo.SIZES["smoke"], stage2_epochs=2)
    demo.run_demo(tmp_path, longer, progress=False, parallel=False, resume=True)
    # Each stage-2 run continues (resume=True) from a copy of the kept geometry-guided model.
    stage1 = {"run": "geometry_guided 2", "epochs": demo.SIZES["smoke"].stage1_epochs}
    assert copied == [(name, stage1, True) for name in STAGE2]


def test_cli_prints_the_table_with_the_control(
    tmp_path: Path, recorded, capsys, monkeypatch: pytest.MonkeyPatch
) -> None:
    from ggsd.cli import main

    # The CLI lets the demo decide; "not on the CPU" makes it train in this process (the
    # recorder), not in two worker processes.
    monkeypatch.setattr(demo, "_device_is_cpu", lambda config: False)
    assert main(["demo", "--smoke", "--quiet", "--output", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    rows = ("2D fusion projection", "pixel-point distillation", "geometry guided", "GGSD (+")
    lines = printed.splitlines()
    starts = [next(i for i, line in enumerate(lines) if line.startswith(row)) for row in rows]
    assert starts == sorted(starts)  # the paper's order
    assert "SYNTHETIC indoor benchmark" in printed and "not ScanNet" in printed
    assert "the teacher sees 90% of the labelled points" in printed  # the fake fusion coverage
    assert "GGSD − control +0.0 mIoU" in printed
    assert recorded.trained == STAGE1 + STAGE2


def _report(miou: float, coverage: float = 1.0) -> SimpleNamespace:
    return SimpleNamespace(scores=SimpleNamespace(miou=miou, macc=miou + 0.1), coverage=coverage)


def _result(*mious: float) -> demo.DemoResult:
    names = [
        "2D fusion projection (teacher)",
        "pixel-point distillation",
        "geometry guided distillation",
        "GGSD (+ self-distillation, voting)",
    ]
    rows = tuple(
        (name, _report(m, 0.9 if i == 0 else 1.0)) for i, (name, m) in enumerate(zip(names, mious))
    )
    return demo.DemoResult(rows, Path("out"), (), 1.0, control=_report(0.5), stage2_epochs=4)


def test_table_has_the_rows_the_verdict_and_the_benchmark_line() -> None:
    table = _result(0.40, 0.45, 0.47, 0.46).table()
    lines = table.splitlines()
    for row in ("2D fusion projection (teacher)", "pixel-point distillation", "GGSD"):
        assert any(line.startswith(row) for line in lines), row
    assert (
        "reproduced: every 3D student beats its fused 2D teacher (+5.0, +7.0, +6.0 mIoU)" in table
    )
    assert lines[-1] == demo.BENCHMARK_LINE
    assert "L_sp −0.2 ± 0.8" in lines[-1] and "L_sd +0.1 ± 1.6" in lines[-1]
    # One student at or below the teacher: the table says so instead.
    below = _result(0.40, 0.45, 0.40, 0.46)
    assert below.student_gains() == pytest.approx((5.0, 0.0, 6.0))
    assert "NOT reproduced" in below.table() and "reproduced: every" not in below.table()


def test_the_demo_preset_is_its_own_and_the_benchmark_is_unchanged() -> None:
    # The benchmark (bench_ablation.py) runs the packaged config as measured: no overrides.
    assert demo.SIZES["benchmark"] == demo.DemoSize(16, 32, 10_000, 80, 20)
    assert demo.SIZES["benchmark"].overrides == ()
    # The demo's own schedule (no augmentation, twice the lr) is an override, never the config's.
    assert set(demo.DEMO_SCHEDULE) <= set(demo.SIZES["default"].overrides)
    assert "train.lr=6e-3" in demo.DEMO_SCHEDULE
    assert any("backbone" in o for o in demo.SIZES["smoke"].overrides)


def test_comparison_png_draws_each_panel_in_the_class_colours(tmp_path: Path) -> None:
    import numpy as np
    from PIL import Image

    from ggsd.render import NO_LABEL_COLOR, palette, render_comparison_png

    rng = np.random.default_rng(0)
    points = rng.uniform(0.0, 3.0, (4000, 3))
    truth = (points[:, 0] > 1.5).astype(np.int64)  # two halves, classes 0 and 1
    teacher = np.where(points[:, 1] > 1.5, -1, truth)  # half unseen
    wrong = np.full(len(points), 2)
    colors = palette(3)
    path = render_comparison_png(
        tmp_path / "cmp.png",
        points,
        (("prediction", wrong), ("truth", truth), ("teacher", teacher)),
        ["wall", "floor", "chair"],
        colors,
        panel_width=200,
        panel_height=150,
    )
    image = np.asarray(Image.open(path).convert("RGB"))
    assert image.shape[1] == 3 * 200 + 240 and image.shape[0] > 150

    def has(panel: int, colour) -> bool:
        tile = image[30:, panel * 200 : (panel + 1) * 200].reshape(-1, 3)
        return bool((tile == np.asarray(colour, np.uint8)).all(axis=1).any())

    assert has(0, colors[2]) and not has(0, colors[0])
    assert has(1, colors[0]) and has(1, colors[1]) and not has(1, colors[2])
    assert has(2, NO_LABEL_COLOR) and has(2, colors[1])


def test_comparison_png_refuses_bad_labels(tmp_path: Path) -> None:
    import numpy as np

    from ggsd.render import palette, render_comparison_png

    points = np.zeros((5, 3))
    args = (["a", "b"], palette(2))
    with pytest.raises(ValueError, match=r"labels of panel 'p' must lie in -1\.\.1"):
        render_comparison_png(tmp_path / "x.png", points, [("p", np.array([0, 1, 2, 0, 0]))], *args)
    with pytest.raises(ValueError, match=r"labels of panel 'p' must be \(5,\) integers"):
        render_comparison_png(tmp_path / "x.png", points, [("p", np.zeros(4, int))], *args)
    with pytest.raises(ValueError, match="colors must have shape"):
        render_comparison_png(
            tmp_path / "x.png", points, [("p", np.zeros(5, int))], ["a"], palette(2)
        )
    with pytest.raises(ValueError, match="panels"):
        render_comparison_png(tmp_path / "x.png", points, [], *args)
    with pytest.raises(ValueError, match="share_of must index one of the 1 panels, got 1"):
        render_comparison_png(
            tmp_path / "x.png", points, [("p", np.zeros(5, int))], *args, share_of=1
        )
    assert not (tmp_path / "x.png").exists()


@pytest.mark.slow  # a real smoke demo (~1 minute on 2 cores)
def test_smoke_demo_prints_the_verdict_and_the_comparison_png(tmp_path: Path, capsys) -> None:
    from PIL import Image

    from ggsd.cli import main

    assert main(["demo", "--smoke", "--quiet", "--output", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    for row in ("2D fusion projection (teacher)", "pixel-point distillation", "GGSD"):
        assert row in printed
    assert "reproduced" in printed and demo.BENCHMARK_LINE in printed
    comparison = tmp_path / "pictures" / f"synthetic_room_004_{demo.COMPARISON}.png"
    assert f"picture: {comparison}" in printed
    with Image.open(comparison) as image:
        assert image.width > 3 * image.height  # three panels side by side and a legend
