"""Evaluation modes, inference (Segmenter), renderings and the CLI commands on a tiny run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from plyfile import PlyData

from ggsd.cli import main
from ggsd.config import load_config
from ggsd.eval.evaluate import evaluate
from ggsd.predict import Segmenter
from ggsd.synthetic.rooms import generate_indoor_scene
from ggsd.text import EmbeddingFile
from ggsd.train.checkpoint import load_model
from ggsd.train.engine import train
from tiny_dataset import make_tiny_dataset, tiny_overrides


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = make_tiny_dataset(tmp_path_factory.mktemp("data"))
    out = tmp_path_factory.mktemp("run")
    train(load_config(None, tiny_overrides(root, out)), progress=False)
    return root, out / "checkpoints" / "last.pt"


def test_eval_modes(run: tuple[Path, Path]) -> None:
    _, checkpoint = run
    model, config = load_model(checkpoint)
    reports = {m: evaluate(model, config, mode=m, progress=False) for m in ("distill", "ensemble")}
    reports["fusion"] = evaluate(None, config, mode="fusion", progress=False)
    for mode, report in reports.items():
        s = report.scores
        assert 0.0 <= s.miou <= 1.0 and s.num_points > 0, mode
        assert s.miou_all <= s.miou + 1e-12  # dividing by all K can only lower the mean
    assert reports["distill"].coverage == 1.0
    assert 0.5 < reports["fusion"].coverage < 1.0  # the tiny teacher sees 80% of the points
    # The tiny teacher is a noisy one-hot of the truth: fusion is far above chance.
    assert reports["fusion"].scores.miou > 0.3
    # Unseen points count as misses (OpenScene's convention) unless skipped: skipping them scores
    # fewer points and can only raise every class's accuracy.
    seen = evaluate(None, config, mode="fusion", unseen="skip", progress=False)
    assert seen.scores.num_points < reports["fusion"].scores.num_points
    assert seen.scores.num_points == round(
        reports["fusion"].coverage * reports["fusion"].scores.num_points
    )
    assert seen.scores.macc > reports["fusion"].scores.macc
    assert seen.unseen == "skip" and reports["fusion"].unseen == "miss"
    table = reports["distill"].table()
    assert "mean (present classes)" in table and "OpenScene" in table


def test_eval_tta_sums_passes(run: tuple[Path, Path]) -> None:
    _, checkpoint = run
    model, config = load_model(checkpoint)
    one = evaluate(model, config, tta=1, progress=False)
    again = evaluate(model, config, tta=1, progress=False)
    assert one.scores.miou == again.scores.miou  # deterministic by default
    evaluate(model, config, tta=3, progress=False)


def test_segmenter_segments_and_queries(run: tuple[Path, Path], tmp_path: Path) -> None:
    _, checkpoint = run
    seg = Segmenter.from_checkpoint(checkpoint)
    scene = generate_indoor_scene(9, 2000).to_scene()
    result = seg.segment(scene.points, ["wall", "floor", "chair"])
    assert result.labels.shape == (2000,) and set(np.unique(result.labels)) <= {0, 1, 2}
    heat = seg.query(scene.points, "chair")
    assert heat.shape == (2000,) and np.all(np.abs(heat) <= 1 + 1e-5)
    with pytest.raises(ValueError, match="names"):
        seg.segment(scene.points, [])
    with pytest.raises(ValueError, match="points"):
        seg.segment(np.zeros((0, 3)), ["wall"])
    assert isinstance(seg.encoder, EmbeddingFile)


def test_cli_eval_predict_query(run: tuple[Path, Path], tmp_path: Path, capsys) -> None:
    _, checkpoint = run
    assert main(["eval", "--checkpoint", str(checkpoint), "--output", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "eval_distill_val.json").read_text())
    assert 0 <= report["miou"] <= 1 and (tmp_path / "eval_distill_val.csv").is_file()
    scene = generate_indoor_scene(4, 3000).to_scene().replace(name="mine")
    ply = tmp_path / "mine.ply"
    from ggsd.render import write_ply

    write_ply(ply, scene.points, (scene.colors * 255).astype(np.uint8))
    assert (
        main(["predict", "--checkpoint", str(checkpoint), "--labels", "wall,floor,table", str(ply)])
        == 0
    )
    out = PlyData.read(str(tmp_path / "mine_ggsd.ply"))
    assert len(out["vertex"]) == 3000 and "label" in out["vertex"].data.dtype.names
    assert (tmp_path / "mine_ggsd.png").stat().st_size > 1000
    # An embeddings file only knows its names: query one of them.
    assert main(["query", "--checkpoint", str(checkpoint), "table", str(ply)]) == 0
    assert (tmp_path / "mine_query.png").is_file() and (tmp_path / "mine_query.ply").is_file()
    printed = capsys.readouterr().out
    assert "wall" in printed and "similarity" in printed


def test_cli_errors_are_clean(tmp_path: Path, capsys) -> None:
    assert main(["eval", "--mode", "distill"]) == 1
    assert "--checkpoint is required" in capsys.readouterr().err
    assert (
        main(["predict", "--checkpoint", str(tmp_path / "none.pt"), "--labels", "a", "x.ply"]) == 1
    )


@pytest.mark.slow  # the real engine end to end; fast cover: tests/test_demo.py
def test_demo_smoke(tmp_path: Path, capsys) -> None:
    assert main(["demo", "--smoke", "--quiet", "--output", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    for row in ("2D fusion projection", "pixel-point distillation", "geometry guided", "GGSD"):
        assert row in printed
    assert "SYNTHETIC" in printed
    assert "control, not a row of the paper" in printed and "GGSD − control" in printed
    assert list((tmp_path / "pictures").glob("*.png"))


def test_demo_trains_stage1_rows_one_by_one_when_not_parallel(tmp_path: Path, monkeypatch) -> None:
    import ggsd.demo as demo
    from ggsd.config import load_config

    calls = []
    monkeypatch.setattr(demo, "train", lambda config, **kw: calls.append(config))
    configs = tuple(
        load_config(None, [f'experiment.output_dir="{tmp_path / name}"', "train.stage1_epochs=3"])
        for name in ("a", "b")
    )
    demo._train_side_by_side(configs, progress=False, parallel=False)
    assert calls == list(configs)
    # The parallel path's progress counts the epochs each run has logged.
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / demo.METRICS).write_text('{"epoch": 1}\n{"epoch": 2}\n')
    assert [demo._epochs_done(c) for c in configs] == [2, 0]


@pytest.mark.slow  # five real demo runs; fast cover: tests/test_demo.py
def test_demo_resume_keeps_the_runs_of_the_same_config(tmp_path: Path) -> None:
    import dataclasses

    from ggsd.demo import SIZES, run_demo

    def stamps() -> dict[str, int]:
        runs = tmp_path / "runs"
        return {p.parts[-3]: p.stat().st_mtime_ns for p in runs.glob("*/checkpoints/last.pt")}

    size = SIZES["smoke"]
    first = run_demo(tmp_path, size, progress=False, parallel=False)
    before = stamps()
    assert sorted(before) == ["geometry_guided", "ggsd", "pixel_point", "stage2_control"]
    again = run_demo(tmp_path, size, progress=False, parallel=False, resume=True)
    assert stamps() == before  # nothing retrained
    assert again.table().splitlines()[2:] == first.table().splitlines()[2:]
    # Another stage-2 length: the stage-1 rows are kept, the stage-2 runs start again.
    longer = dataclasses.replace(size, stage2_epochs=size.stage2_epochs + 1)
    run_demo(tmp_path, longer, progress=False, parallel=False, resume=True)
    after = stamps()
    assert {k for k in after if after[k] == before[k]} == {"geometry_guided", "pixel_point"}
    # Without resume every run trains afresh.
    run_demo(tmp_path, longer, progress=False, parallel=False)
    fresh = stamps()
    assert all(fresh[k] != after[k] for k in after)
    # Data of another size is written afresh (not reused), and no run of the old data is kept.
    more_val = dataclasses.replace(longer, val_scenes=size.val_scenes + 1)
    run_demo(tmp_path, more_val, progress=False, parallel=False, resume=True)
    assert len(list((tmp_path / "data" / "synthetic_3d" / "val").glob("*.pth"))) == 3
    assert all(stamps()[k] != fresh[k] for k in fresh)


@pytest.mark.parametrize("value", ["0", "-3", "two"])
@pytest.mark.parametrize("command", ["predict", "eval"])
def test_cli_tta_must_be_a_positive_integer(command: str, value: str, capsys) -> None:
    # --tta 0 and --tta -3 used to run silently as 1.
    argv = {
        "predict": ["predict", "--checkpoint", "x.pt", "--labels", "a", "--tta", value, "x.ply"],
        "eval": ["eval", "--checkpoint", "x.pt", "--tta", value],
    }[command]
    with pytest.raises(SystemExit) as exited:
        main(argv)
    assert exited.value.code == 2
    assert "argument --tta:" in capsys.readouterr().err


def test_api_tta_must_be_positive() -> None:
    from ggsd.builders import build_model

    config = load_config(None, ["model.backbone=MinkUNet14A", "model.out_channels=16"])
    seg = Segmenter(build_model(config), config)
    with pytest.raises(ValueError, match="tta must be in 1"):
        seg.segment(np.zeros((10, 3), np.float32), ["a"], tta=0)
