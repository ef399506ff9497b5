"""``ggsd demo``: the whole method on a SYNTHETIC benchmark, on CPU, in minutes.

1. Writes a synthetic indoor dataset in the OpenScene layout (generated rooms, a simulated 2D
   teacher fused onto the points, VCCS superpoints): :mod:`ggsd.synthetic.dataset`.
2. Trains the rows of the paper's Table 4 with the real training engine:

   * *pixel-point distillation* (OpenScene): ``L_p`` only, for the stage-1 epochs;
   * *geometry guided distillation*: ``L_p + L_sp`` for the stage-1 epochs;
   * *GGSD*: the geometry-guided model continued for the stage-2 epochs with ``L_d + L_sd``
     (EMA pseudo-labels voted within superpoints) — the paper's protocol, whose GGSD trains
     70 + 30 epochs against 70 for the rows above.
3. Evaluates each on the validation scenes, plus the fused teacher itself ("2D fusion
   projection", its unseen points counted as wrong as in OpenScene's evaluation; the score on
   the seen points alone is printed too), prints the table and writes PLY/PNG renderings of a
   validation scene.

The pixel-point and geometry-guided rows are independent: on a CPU with several cores they
train at the same time in two processes, each on half the cores (small sparse convolutions use
a second thread poorly: measured on 2 cores, two 1-thread runs side by side took 10.1 s/epoch each
against 9.0 s/epoch for one 2-thread run, 1.8× the throughput), then GGSD and its control the same
way.

Everything is synthetic and says so; no number printed here is a ScanNet result.
"""

from __future__ import annotations

import concurrent.futures
import json
import multiprocessing
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np
from tqdm.auto import tqdm

from ggsd.config import Config, load_config, to_toml
from ggsd.eval.evaluate import EvalReport, evaluate
from ggsd.io import atomic_write_text
from ggsd.train import checkpoint as ckpt
from ggsd.train.engine import train

CONFIG = Path(__file__).resolve().parent / "configs" / "synthetic_indoor.toml"


@dataclass(frozen=True)
class DemoSize:
    """How big the demo is (scenes, points per scene, epochs) and what it trains.

    ``overrides``: ``section.key=value`` settings applied on top of the packaged config (as
    ``ggsd train --set``), e.g. a smaller network; the benchmark's presets have none.
    """

    train_scenes: int
    val_scenes: int
    num_points: int
    stage1_epochs: int
    stage2_epochs: int
    num_frames: int = 25
    overrides: tuple[str, ...] = ()


#: A smaller network for the smoke run: MinkUNet14S (a quarter of MinkUNet14A's multiply-adds)
#: at 8 cm voxels.
DEMO_NETWORK = ('model.backbone="MinkUNet14S"', "data.voxel_size=0.08")

#: The demo's schedule: Adam at twice the benchmark's lr, and no augmentation. The generated
#: rooms are axis-aligned, z up, like ScanNet's; learning invariance to rotations, flips and
#: scales costs more epochs than ten minutes hold (docs/synthetic_benchmark.md has the learning
#: curves). The benchmark keeps the packaged config's schedule and augmentation.
DEMO_SCHEDULE = (
    "train.lr=6e-3",
    "data.augment.rotate_z=false",
    "data.augment.flip=false",
    "data.augment.scale_min=1.0",
    "data.augment.scale_max=1.0",
)

SIZES = {
    "smoke": DemoSize(4, 2, 4000, 2, 1, num_frames=6, overrides=(*DEMO_NETWORK, *DEMO_SCHEDULE)),
    # Under 10 minutes on 2 cores (the stage-1 rows side by side): more rooms and fewer epochs
    # (the same optimiser steps) generalise better than more epochs on fewer rooms.
    "default": DemoSize(32, 8, 10_000, 15, 5, overrides=DEMO_SCHEDULE),
    # The synthetic indoor benchmark (benchmarks/bench_ablation.py): 16 training rooms and the
    # packaged config's schedule and augmentation, with a stage 1 long enough to converge (stage
    # 2's self-training needs it), scored on 32 validation rooms (~22 minutes on 2 cores). On 8
    # rooms, as the demo, a step between two rows moved by up to 2.4 mIoU against the same
    # models on 32 rooms: whole classes of a room flip between confusable names (floor / picture).
    "benchmark": DemoSize(16, 32, 10_000, 80, 20),
    "large": DemoSize(48, 12, 20_000, 40, 20),
}


@dataclass(frozen=True)
class DemoResult:
    """The rows of the ablation table."""

    rows: tuple[tuple[str, EvalReport], ...]
    output_dir: Path
    pictures: tuple[Path, ...]
    seconds: float
    fusion_seen: Optional[EvalReport] = None  # the teacher scored on the points it sees only
    # The geometry-guided model trained for the stage-2 epochs without L_sd (GGSD's control).
    control: Optional[EvalReport] = None
    stage2_epochs: int = 0

    def table(self) -> str:
        """The table the demo prints."""
        lines = [
            "SYNTHETIC indoor benchmark (generated rooms, simulated 2D teacher) — not ScanNet",
            f"{'method':<36} {'mIoU':>6} {'mAcc':>6} {'gain':>6}",
        ]
        previous: Optional[float] = None
        for name, report in self.rows:
            miou = 100 * report.scores.miou
            gain = "" if previous is None else f"{miou - previous:+6.1f}"
            lines.append(f"{name:<36} {miou:6.1f} {100 * report.scores.macc:6.1f} {gain:>6}")
            previous = miou
        fusion = self.rows[0][1]
        if fusion.coverage < 1.0:
            note = (
                f"(the teacher sees {100 * fusion.coverage:.0f}% of the labelled points; the rest "
                "count as wrong, as in OpenScene's evaluation"
            )
            if self.fusion_seen is not None:
                s = self.fusion_seen.scores
                note += f"; on the seen points alone: {100 * s.miou:.1f} / {100 * s.macc:.1f}"
            lines.append(note + ")")
        if self.control is not None:
            c, ggsd = self.control.scores, self.rows[-1][1].scores
            lines.append(
                f"(control, not a row of the paper: the geometry-guided model trained the same "
                f"{self.stage2_epochs} stage-2 epochs without L_sd: {100 * c.miou:.1f} / "
                f"{100 * c.macc:.1f}; GGSD − control {100 * (ggsd.miou - c.miou):+.1f} mIoU)"
            )
        lines.append(self.verdict())
        lines.append(BENCHMARK_LINE)
        return "\n".join(lines)

    def student_gains(self) -> tuple[float, ...]:
        """Each student row's mIoU (every row after the first) minus the teacher's, in points."""
        teacher = self.rows[0][1].scores.miou
        return tuple(100 * (report.scores.miou - teacher) for _, report in self.rows[1:])

    def verdict(self) -> str:
        """One line: whether every student scored above the fused teacher, by how much."""
        gains = self.student_gains()
        each = ", ".join(f"{g:+.1f}" for g in gains)
        if gains and min(gains) > 0:
            return (
                f"reproduced: every 3D student beats its fused 2D teacher ({each} mIoU), the "
                f"paper's first claim (the full benchmark: {BENCHMARK_STUDENTS})"
            )
        return (
            f"NOT reproduced at this size: the students against their fused 2D teacher {each} "
            f"mIoU (the full benchmark: {BENCHMARK_STUDENTS})"
        )


#: What the synthetic indoor benchmark (docs/synthetic_benchmark.md, 5 seeds, 32 validation
#: rooms) measured; the demo's table quotes it, as its own 8 rooms cannot resolve these steps.
BENCHMARK_STUDENTS = "pixel-point +12.5 ± 2.5 over the teacher, on 5/5 seeds"
BENCHMARK_LINE = (
    "L_sp and L_sd: the full benchmark (python benchmarks/bench_ablation.py --seeds 0 1 2 3 4, "
    "32 validation rooms) measures L_sp −0.2 ± 0.8 and L_sd +0.1 ± 1.6 mIoU (GGSD − control): "
    "within noise on this synthetic data (the paper: +0.6 and +3.0), as are this table's steps "
    "between the student rows on its few validation rooms"
)


def run_demo(
    output_dir: Path,
    size: DemoSize,
    *,
    seed: int = 0,
    progress: bool = True,
    config_path: Path = CONFIG,
    reuse_data: bool = True,
    parallel: Optional[bool] = None,
    resume: bool = False,
) -> DemoResult:
    """Runs the demo into ``output_dir`` and returns its table.

    ``parallel``: train the two stage-1 rows side by side in two processes (default: when the
    training device is the CPU and it has at least 2 cores).
    ``resume``: keep each run of an earlier (killed or finished) demo in this folder whose saved
    config is this run's, and continue it from its last checkpoint; other runs start afresh.
    """
    from ggsd.synthetic.dataset import write_synthetic_dataset
    from ggsd.text import MiniLMTextEncoder

    start = time.perf_counter()
    output_dir = Path(output_dir)
    data = output_dir / "data"
    marker = data / "COMPLETE"
    encoder = MiniLMTextEncoder()
    # What the data was generated with: data of another size or seed is written afresh.
    wanted = json.dumps(
        {
            "train_scenes": size.train_scenes,
            "val_scenes": size.val_scenes,
            "num_points": size.num_points,
            "num_frames": size.num_frames,
            "seed": seed,
        },
        sort_keys=True,
    )
    if not (reuse_data and marker.is_file() and marker.read_text().strip() == wanted):
        # Runs of other data are not continued.
        resume = False
        shutil.rmtree(data, ignore_errors=True)
        print(f"writing the synthetic dataset to {data} ...", flush=True)
        info = write_synthetic_dataset(
            data,
            encoder,
            train_scenes=size.train_scenes,
            val_scenes=size.val_scenes,
            num_points=size.num_points,
            num_frames=size.num_frames,
            seed=seed,
            progress=progress,
        )
        atomic_write_text(marker, wanted + "\n")
        print(
            f"  {len(info.train)} train + {len(info.val)} val scenes, {size.num_points:,} points "
            f"each; the teacher sees {100 * info.coverage:.0f}% of the points",
            flush=True,
        )
    common = [
        f'data.root="{data}"',
        f"experiment.seed={seed}",
        f"train.stage1_epochs={size.stage1_epochs}",
        f"train.stage2_epochs={size.stage2_epochs}",
        *size.overrides,
    ]

    def prepare(
        name: str, *overrides: str, resume_from: Optional[Path] = None, keep: bool = True
    ) -> Config:
        out = output_dir / "runs" / name
        config = load_config(config_path, [*common, f'experiment.output_dir="{out}"', *overrides])
        if resume and keep and _same_run(config, out):
            print(f"continuing {name} (its checkpoint has this config)", flush=True)
            kept.add(name)
            return config
        # No checkpoint or metrics of an earlier demo in this folder (the metrics count the
        # epochs of this run for the progress bar).
        for stale in (ckpt.last_path(out), out / METRICS):
            stale.unlink(missing_ok=True)
        if resume_from is not None:
            (out / "checkpoints").mkdir(parents=True, exist_ok=True)
            shutil.copyfile(resume_from, ckpt.last_path(out))
        return config

    def score(config: Config, mode: str = "distill", unseen: str = "miss") -> EvalReport:
        from ggsd.train.checkpoint import load_model

        model = None
        if mode != "fusion":
            model, _ = load_model(ckpt.last_path(config.experiment.output_dir))
        return evaluate(model, config, mode=mode, unseen=unseen, encoder=encoder, progress=False)

    kept: set[str] = set()
    # The paper's protocol (§4.1): every distillation row trains stage 1 for the same epochs;
    # GGSD continues the geometry-guided model with the stage-2 epochs.
    pixel = prepare("pixel_point", "train.superpoint_loss=false", "train.stage2_epochs=0")
    geometry = prepare("geometry_guided", "train.stage2_epochs=0")
    _train_side_by_side((pixel, geometry), progress, parallel, resume=resume)
    stage1 = ckpt.last_path(geometry.experiment.output_dir)
    # Stage-2 runs are continued only on top of the same stage-1 model.
    same_stage1 = "geometry_guided" in kept
    ggsd_cfg = prepare("ggsd", resume_from=stage1, keep=same_stage1)
    # The control: the same stage-2 epochs and schedule without L_sd, so that the table can
    # say how much of GGSD's step is self-distillation and how much is more training.
    control = prepare(
        "stage2_control", "train.self_distillation=false", resume_from=stage1, keep=same_stage1
    )
    _train_side_by_side((ggsd_cfg, control), progress, parallel, resume=True, from_stage1=True)
    rows = (
        ("2D fusion projection (teacher)", score(pixel, "fusion")),
        ("pixel-point distillation", score(pixel)),
        ("geometry guided distillation", score(geometry)),
        ("GGSD (+ self-distillation, voting)", score(ggsd_cfg)),
    )
    pictures = _pictures(ggsd_cfg, output_dir / "pictures", encoder)
    seen = score(pixel, "fusion", unseen="skip")
    return DemoResult(
        rows,
        output_dir,
        pictures,
        time.perf_counter() - start,
        seen,
        score(control),
        size.stage2_epochs,
    )


METRICS = "metrics.jsonl"


def _same_run(config: Config, out: Path) -> bool:
    """Whether ``out`` holds a checkpoint of a run of exactly ``config`` (its saved config)."""
    saved = out / "config.toml"
    return (
        ckpt.last_path(out).is_file() and saved.is_file() and saved.read_text() == to_toml(config)
    )


def _train_side_by_side(
    configs: tuple[Config, ...],
    progress: bool,
    parallel: Optional[bool],
    resume: bool = False,
    from_stage1: bool = False,
) -> None:
    """Trains independent runs, in parallel processes on a multi-core CPU, else one by one.

    ``resume``: each run continues from its last checkpoint where it has one (a kept run from
    where it stopped, a stage-2 run from the copy of the stage-1 model). ``from_stage1``: the runs
    are stage-2 runs whose metrics start at the end of stage 1 (for the progress bar).
    """
    cores = os.cpu_count() or 1
    if parallel is None:
        parallel = cores >= 2 and _device_is_cpu(configs[0])
    if not parallel:
        for config in configs:
            print(f"training: {Path(config.experiment.output_dir).name}", flush=True)
            train(config, resume=resume, progress=progress)
        return
    names = " and ".join(Path(c.experiment.output_dir).name for c in configs)
    threads = max(1, cores // len(configs))
    print(f"training: {names}, side by side ({threads} thread(s) each)", flush=True)
    # Each run's metrics file gets one line per epoch it trains from its start.
    final = sum(
        c.train.stage2_epochs + (0 if from_stage1 else c.train.stage1_epochs) for c in configs
    )
    done = sum(_epochs_done(c) for c in configs)
    with worker_pool(len(configs)) as pool:
        futures = [pool.submit(_train_worker, config, threads, resume) for config in configs]
        with tqdm(
            total=final, initial=done, desc="epochs", unit="epoch", disable=not progress
        ) as bar:
            while not all(f.done() for f in futures):
                concurrent.futures.wait(futures, timeout=1.0)
                bar.update(sum(_epochs_done(c) for c in configs) - bar.n)
        for future in futures:
            future.result()  # re-raises a worker's exception here


def worker_pool(workers: int) -> concurrent.futures.ProcessPoolExecutor:
    """A pool of ``workers`` spawned processes that end when this process ends.

    spawn: a fresh interpreter per run (forking a process that holds torch's thread pools is
    unsafe). Each worker starts with :func:`end_with_parent`, so a demo killed with SIGKILL (no
    cleanup runs in it) does not leave its training runs going on and writing checkpoints.
    """
    context = multiprocessing.get_context("spawn")
    return concurrent.futures.ProcessPoolExecutor(
        workers, mp_context=context, initializer=end_with_parent, initargs=(os.getpid(),)
    )


#: Seconds between the watchdog's checks that the parent process is alive.
WATCHDOG_PERIOD = 0.5


def end_with_parent(parent_pid: int, *, use_prctl: bool = True) -> None:
    """Makes this (worker) process end when the process ``parent_pid`` ends.

    Linux: ``prctl(PR_SET_PDEATHSIG, SIGTERM)``, the kernel's signal when the parent dies. Every
    platform (and the case where prctl is unavailable): a daemon thread that checks
    ``os.getppid()`` every :data:`WATCHDOG_PERIOD` seconds; an orphan is re-parented (to init
    or a subreaper), so a changed parent id means the parent is gone, and the thread ends the
    process with ``os._exit`` (files ggsd writes are atomic: nothing is left half-written).

    Args:
        parent_pid: the parent's pid, read in the parent (if it has already died when this
            runs, the worker exits at once).
        use_prctl: use prctl where available (False: the watchdog alone, for tests).
    """
    import signal
    import sys
    import threading

    if use_prctl and sys.platform.startswith("linux"):
        import ctypes

        try:
            libc = ctypes.CDLL(None, use_errno=True)
            pr_set_pdeathsig = 1
            libc.prctl(pr_set_pdeathsig, signal.SIGTERM, 0, 0, 0)
        except (OSError, AttributeError):  # no prctl in this libc: the watchdog remains
            pass
    if os.getppid() != parent_pid:  # the parent died before the signal was armed
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(WATCHDOG_PERIOD)
        os._exit(1)

    threading.Thread(target=watch, name="ggsd-parent-watchdog", daemon=True).start()


def _train_worker(config: Config, threads: int, resume: bool) -> None:
    import torch

    from ggsd.allocator import retain_freed_memory

    retain_freed_memory()  # a spawned process: the CLI's setting is not inherited
    torch.set_num_threads(threads)
    train(config, resume=resume, progress=False)


def _epochs_done(config: Config) -> int:
    """Epochs logged so far by a run (its metrics file, rewritten atomically, has one line each)."""
    path = Path(config.experiment.output_dir) / METRICS
    return len(path.read_text().splitlines()) if path.is_file() else 0


def _device_is_cpu(config: Config) -> bool:
    import torch

    device = config.experiment.device
    return device == "cpu" or (device == "auto" and not torch.cuda.is_available())


def _pictures(config: Config, folder: Path, encoder: Any) -> tuple[Path, ...]:
    """Pictures of the first validation scene of ``config``'s run (GGSD's) into ``folder``.

    The first is the :data:`COMPARISON` PNG: the model's prediction, the ground truth and the
    fused teacher (the table's 2D fusion row) side by side, each with its mIoU on this room.
    """
    import torch

    from ggsd.builders import build_source, class_embeddings, label_set, label_texts
    from ggsd.eval.evaluate import predict_scene
    from ggsd.eval.metrics import ConfusionMatrix
    from ggsd.predict import Segmentation, Segmenter, save_heatmap, save_segmentation
    from ggsd.render import palette, render_comparison_png

    labels = label_set(config)
    checkpoint = ckpt.last_path(config.experiment.output_dir)
    model, _ = ckpt.load_model(checkpoint)
    model.eval()
    scene = build_source(config, config.data.val_split, teacher=True, superpoints=False).load(0)
    if scene.labels is None:
        raise ValueError(f"validation scene {scene.name} has no labels")
    # The texts the model was trained and is scored with, and the table's prediction rule.
    prompts = class_embeddings(config, label_texts(config), encoder=encoder)
    prompts = prompts.to(next(model.parameters()).device)
    with torch.no_grad():
        student = predict_scene(model, scene, prompts, labels, config, "distill")
    teacher = predict_scene(None, scene, prompts, labels, config, "fusion")
    gt = np.asarray(scene.labels, np.int64)
    truth = np.where(gt == labels.ignore_index, -1, gt)

    def room_miou(pred: np.ndarray) -> float:
        matrix = ConfusionMatrix(labels.class_names, ignore_index=labels.ignore_index)
        keep = (pred >= 0) & (gt != labels.ignore_index)
        matrix.update(pred[keep], gt[keep])
        matrix.update_missed(gt[(pred < 0) & (gt != labels.ignore_index)])
        return 100 * matrix.scores().miou

    written = [
        render_comparison_png(
            folder / f"{scene.name}_{COMPARISON}.png",
            scene.points,
            (
                (f"GGSD student: {room_miou(student):.1f} mIoU on this room", student),
                ("ground truth (synthetic room)", truth),
                (f"fused 2D teacher (grey: unseen): {room_miou(teacher):.1f} mIoU", teacher),
            ),
            labels.class_names,
            palette(len(labels.class_names)),
            share_of=1,
        )
    ]
    seg = Segmenter.from_checkpoint(checkpoint, encoder=encoder)
    by_prompt = seg.segment(scene.points, list(label_texts(config)), colors=scene.colors)
    result = Segmentation(
        labels.prompt_to_class_labels(by_prompt.labels), by_prompt.scores, labels.class_names
    )
    written.extend(save_segmentation(folder / f"{scene.name}_ggsd", scene.points, result))
    heat = seg.query(scene.points, "a chair in a scene", colors=scene.colors)
    written.extend(save_heatmap(folder / f"{scene.name}_query_chair", scene.points, heat, "chair"))
    return tuple(p for p in written if p.suffix in (".png", ".ply"))


#: File name (after the scene's) of the demo's main picture: the GGSD student's prediction,
#: the ground truth and the fused teacher side by side.
COMPARISON = "ggsd_truth_teacher"
