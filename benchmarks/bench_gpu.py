"""GPU training benchmark: the old path (Rust maps in the loader's workers, one kernel launch per
kernel offset) and the new one (maps built on the GPU, grouped convolution) side by side.

    python benchmarks/bench_gpu.py                       # one CUDA GPU, about 3 minutes
    python benchmarks/bench_gpu.py --device cpu --quick  # the same code at toy size (CI smoke)

On a machine where ggsd is not installed, run it from a checkout with the built extension
(``python/ggsd/_geom.abi3.so``) and ``PYTHONPATH=python``.

Data: ``--rooms`` generated rooms (``ggsd.synthetic.rooms``; 200k surface points ≈ 145k voxels at
2 cm each, ScanNet-size) in OpenScene's layout: scene files, fused teacher features (float16,
512-d, a chunk of ``--chunk`` points per scene as in OpenScene's training files), VCCS
superpoints at the paper's parameters, and a text-embedding file. Nothing is downloaded.

Sections (every time is the best of the repeats unless it says otherwise; the machine is
shared with the loader's workers):

* ``maps``: building every kernel map MinkUNet18A needs for one batch of all rooms — the Rust
  builder on the CPU (what each worker did per batch) and the torch builder on the device.
* ``network``: forward, and forward + backward, of MinkUNet18A under autocast (bfloat16 on
  CUDA) on that batch for each convolution path; ``GF/s`` counts the convolutions' logical
  matmuls (2·rows·C_in·C_out per kernel offset, backward = 2× forward); ``mm share`` = the time
  ``torch.mm`` in the same dtype takes for exactly those matmul shapes (contiguous operands, no
  gather or scatter; the backward's two products per offset included), divided by the
  network's time; ``peak MiB`` = peak device memory of the forward + backward.
* ``train step``: end-to-end steps of ``ggsd.train.engine.train_step`` through the real
  ``DataLoader`` with ``--workers`` workers (stage 1: ``L_p + L_sp``; stage 2: + EMA forward,
  voting, ``L_sd``); ``s/step`` = wall time of ``--steps`` steps after ``--warmup`` steps,
  divided by the steps; ``GPU busy`` = the share of a second run of as many steps during which
  at least one CUDA kernel ran (from ``torch.profiler``); ``loader s/batch`` = the loader alone.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import multiprocessing
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Iterator, Optional

import numpy as np
import torch

from ggsd import geom
from ggsd.builders import build_model, build_source, class_embeddings, label_texts
from ggsd.config import Config, load_config
from ggsd.data.openscene import (
    features_path,
    scene_3d_path,
    superpoints_path,
    write_fused_features,
    write_scene_3d,
    write_superpoints,
)
from ggsd.loader.batch import collate
from ggsd.loader.dataloader import make_loader
from ggsd.loader.dataset import DistillationDataset
from ggsd.loader.transforms import build_transforms
from ggsd.nn import functional as conv_functional
from ggsd.nn.functional import count_flops
from ggsd.synthetic.dataset import write_random_class_embeddings
from ggsd.synthetic.rooms import generate_indoor_scene
from ggsd.train import distributed, engine

DIM = 512  # LSeg's feature width
VOXEL = 0.02
TEACHER = "bench"


# -- data -------------------------------------------------------------------------------------


def _write_room(args: tuple[Path, int, int, int, np.ndarray]) -> int:
    root, index, points, chunk, class_embedding = args
    rng = np.random.default_rng(1000 + index)
    scene = generate_indoor_scene(index, points).to_scene().replace(name=f"room{index:03d}")
    write_scene_3d(scene_3d_path(root, "synthetic", "train", scene.name), scene)
    mask = np.zeros(scene.num_points, bool)
    mask[rng.choice(scene.num_points, min(chunk, scene.num_points), replace=False)] = True
    gt = np.where(scene.labels == 255, 0, scene.labels)[mask]
    features = class_embedding[gt] + 0.3 * rng.normal(size=(int(mask.sum()), DIM))
    write_fused_features(
        features_path(root, "synthetic", TEACHER, scene.name, 0), features.astype(np.float16), mask
    )
    ids = geom.vccs(scene.points, scene.colors, scene.normals, voxel_size=VOXEL)  # the paper's
    write_superpoints(superpoints_path(root, "synthetic", scene.name), ids, {"voxel_size": VOXEL})
    return int(geom.voxelize(scene.points, VOXEL).num_voxels)


def make_data(root: Path, rooms: int, points: int, chunk: int) -> list[int]:
    """Writes the rooms, features, superpoints and ``embeddings.pt``; voxels per room."""
    root.mkdir(parents=True, exist_ok=True)
    class_embedding = write_random_class_embeddings(
        root / "embeddings.pt", "scannet20", DIM, np.random.default_rng(0)
    )
    jobs = [(root, i, points, chunk, class_embedding) for i in range(rooms)]
    processes = max(1, min(rooms, (os.cpu_count() or 1)))
    if processes == 1:
        return [_write_room(job) for job in jobs]
    with multiprocessing.get_context("spawn").Pool(processes) as pool:
        return pool.map(_write_room, jobs)


def bench_config(args: argparse.Namespace, root: Path, output: Path) -> Config:
    return load_config(
        None,
        [
            f'data.root="{root}"',
            "data.dataset=synthetic",
            f"data.teacher={TEACHER}",
            f"data.voxel_size={VOXEL}",
            f"data.num_workers={args.workers}",
            f"model.backbone={args.backbone}",
            f"model.out_channels={DIM}",
            "text.encoder=file",
            f'text.weights="{root / "embeddings.pt"}"',
            "train.stage1_epochs=1",
            "train.stage2_epochs=1",
            f"train.batch_size={args.rooms}",
            "train.amp=true",
            f'experiment.output_dir="{output}"',
            f"experiment.device={args.device}",
        ],
    )


class _Repeated:
    """A scene source whose ``len`` is ``times`` × the source's (scene ``i % n``)."""

    def __init__(self, source: Any, times: int) -> None:
        self.source, self.times = source, times

    def __len__(self) -> int:
        return len(self.source) * self.times

    def load(self, index: int, rng: Optional[np.random.Generator] = None) -> Any:
        return self.source.load(index % len(self.source), rng)


# -- convolution paths ------------------------------------------------------------------------

#: (label, sparse-conv implementation, where kernel maps are built in the training loader)
PATHS = (("old", "loop", "workers"), ("new", "auto", "device"))


def network_implementations(device: torch.device) -> list[tuple[str, str]]:
    """(label, implementation) rows of the network table: the old loop, what ``auto`` runs,
    and on CUDA the grouped and Triton strategies by name."""
    rows = [("old", "loop"), ("new", "auto")]
    if device.type == "cuda":
        rows += [("", "grouped"), ("", "triton")]
    return rows


@contextlib.contextmanager
def conv_implementation(name: str) -> Iterator[None]:
    """Runs the block with the sparse convolution's ``name`` implementation."""
    with conv_functional.use_implementation(name):
        yield


# -- timing -----------------------------------------------------------------------------------


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def best_time(fn: Callable[[], Any], device: torch.device, repeats: int) -> float:
    """Best wall time of ``fn`` over ``repeats`` calls, the device synchronized around each."""
    best = float("inf")
    for _ in range(repeats):
        synchronize(device)
        start = time.perf_counter()
        fn()
        synchronize(device)
        best = min(best, time.perf_counter() - start)
    return best


def mm_reference_seconds(
    matmuls: list[tuple[int, int, int]], dtype: torch.dtype, device: torch.device, backward: bool
) -> float:
    """Seconds ``torch.mm`` takes for the matmul shapes (rows, C_in, C_out) of a forward pass
    (``backward``: plus grad-input ``(rows, C_out)·(C_out, C_in)`` and grad-weight
    ``(C_in, rows)·(rows, C_out)`` of each), each distinct shape timed once, best of 3.
    """
    counts: dict[tuple[int, int, int], int] = {}
    for shape in matmuls:
        counts[shape] = counts.get(shape, 0) + 1
    total = 0.0
    for (rows, c_in, c_out), count in counts.items():
        products = [((rows, c_in), (c_in, c_out))]
        if backward:
            products += [((rows, c_out), (c_out, c_in)), ((c_in, rows), (rows, c_out))]
        for a_shape, b_shape in products:
            a = torch.randn(a_shape, device=device, dtype=dtype)
            b = torch.randn(b_shape, device=device, dtype=dtype)
            torch.mm(a, b)  # warm-up (cuBLAS heuristics, allocator)
            total += count * best_time(lambda a=a, b=b: torch.mm(a, b), device, 3)
    return total


def gpu_busy_fraction(profiler: Any, wall: float) -> Optional[float]:
    """Share of ``wall`` seconds during which at least one CUDA kernel ran (interval union)."""
    intervals = []
    for event in profiler.events():
        if getattr(event, "device_type", None) == torch.autograd.DeviceType.CUDA:
            intervals.append((event.time_range.start, event.time_range.end))
    if not intervals or wall <= 0:
        return None
    intervals.sort()
    busy, (start, end) = 0.0, intervals[0]
    for lo, hi in intervals[1:]:
        if lo > end:
            busy += end - start
            start, end = lo, hi
        else:
            end = max(end, hi)
    busy += end - start
    return min(1.0, busy * 1e-6 / wall)  # profiler times are in microseconds


# -- sections ---------------------------------------------------------------------------------


def one_batch(config: Config, model: torch.nn.Module, rooms: int) -> Any:
    source = build_source(config, config.data.train_split, superpoints=True)
    scenes = [source.load(i, np.random.default_rng(i)) for i in range(rooms)]
    return collate(scenes, voxel_size=config.data.voxel_size, input_kind=config.data.input_features)


def bench_maps(batch: Any, model: torch.nn.Module, device: torch.device, repeats: int) -> dict:
    keys = list(model.kernel_map_keys())

    def build(on: torch.device) -> float:
        best = float("inf")
        for _ in range(repeats):
            moved = batch.to(on)
            context = moved.input.context
            context.maps.clear()
            context.time_maps = True
            context.map_seconds = 0.0
            for stride in [s for s in context.coords if s != 1]:
                del context.coords[stride]
            moved.input.precompute(keys)
            best = min(best, context.map_seconds)
        return best

    result = {"rust_cpu_ms": 1e3 * build(torch.device("cpu"))}
    result["torch_device_ms"] = 1e3 * build(device)
    return result


def bench_network(
    batch: Any,
    model: torch.nn.Module,
    device: torch.device,
    dtype: Optional[torch.dtype],
    repeats: int,
) -> dict:
    batch = engine.prepare_batch(batch, model, device)
    sparse = batch.input
    model.train()
    with engine.autocast(device, dtype), count_flops() as counter:
        model(sparse)
    mm_dtype = dtype or torch.float32
    reference_fwd = mm_reference_seconds(counter.matmuls, mm_dtype, device, backward=False)
    reference_step = mm_reference_seconds(counter.matmuls, mm_dtype, device, backward=True)
    rows = {}
    for label, implementation in network_implementations(device):
        try:
            with conv_implementation(implementation):
                rows[label or implementation] = _time_network(
                    model,
                    sparse,
                    device,
                    dtype,
                    repeats,
                    counter.flops,
                    reference_fwd,
                    reference_step,
                    implementation,
                )
        except Exception as err:
            print(f"  ({implementation}: not run: {type(err).__name__}: {err})")
    return {
        "voxels": int(sparse.num_sites),
        "forward_gflop": counter.flops / 1e9,
        "matmuls": len(counter.matmuls),
        "mm_dtype": str(mm_dtype).replace("torch.", ""),
        "mm_reference_forward_ms": 1e3 * reference_fwd,
        "mm_reference_forward_backward_ms": 1e3 * reference_step,
        "paths": rows,
    }


def _time_network(
    model: torch.nn.Module,
    sparse: Any,
    device: torch.device,
    dtype: Optional[torch.dtype],
    repeats: int,
    flops: int,
    reference_fwd: float,
    reference_step: float,
    implementation: str,
) -> dict:
    """One row of the network table: forward and forward + backward of ``implementation``."""

    def forward() -> None:
        with torch.no_grad(), engine.autocast(device, dtype):
            model(sparse)

    def step() -> None:
        with engine.autocast(device, dtype):
            out = model(sparse).features
        out.float().square().mean().backward()

    forward()
    step()
    model.zero_grad(set_to_none=True)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        before = torch.cuda.memory_allocated(device)
    fwd = best_time(forward, device, repeats)
    both = best_time(step, device, repeats)
    peak = (
        (torch.cuda.max_memory_allocated(device) - before) / 2**20
        if device.type == "cuda"
        else float("nan")
    )
    model.zero_grad(set_to_none=True)
    return {
        "implementation": implementation,
        "forward_ms": 1e3 * fwd,
        "forward_backward_ms": 1e3 * both,
        "forward_gflops": flops / fwd / 1e9,
        "forward_backward_gflops": 3 * flops / both / 1e9,
        "forward_mm_share": reference_fwd / fwd,
        "forward_backward_mm_share": reference_step / both,
        "peak_mib": peak,
    }


def loader_throughput(loader: Any, batches: int) -> float:
    """Seconds per batch of ``loader`` alone, after its first batch (worker start-up)."""
    iterator = iter(loader)
    next(iterator)
    start = time.perf_counter()
    for _ in range(batches):
        next(iterator)
    return (time.perf_counter() - start) / batches


def bench_steps(
    config: Config,
    args: argparse.Namespace,
    *,
    stage: int,
    implementation: str,
    maps_in_workers: bool,
) -> dict:
    device = torch.device(args.device)
    info = distributed.DistInfo(device=device)
    steps = args.warmup + 2 * args.steps
    state = engine.build_state(config, info, total_steps=4 * steps, stage1_steps=2 * steps)
    text = None
    if stage == 2:
        state.epoch = config.train.stage1_epochs
        engine._begin_stage2(state, config)
        text = class_embeddings(config, label_texts(config)).to(device)
    source = _Repeated(build_source(config, config.data.train_split, superpoints=True), steps + 1)
    dataset = DistillationDataset(
        source, build_transforms(config.data.augment, train=True, max_points=0), seed=0
    )
    if maps_in_workers:
        collate_fn = functools.partial(
            collate,
            voxel_size=config.data.voxel_size,
            input_kind=config.data.input_features,
            map_keys=tuple(state.model.kernel_map_keys()),
        )
    else:
        collate_fn = engine.collate_for(config, state.model, device)
    loader = make_loader(
        dataset,
        batch_size=config.train.batch_size,
        collate_fn=collate_fn,
        shuffle=True,
        num_workers=config.data.num_workers,
        transport=config.data.worker_transport,
    )
    scaler = engine.grad_scaler(config, device)
    loader_seconds = loader_throughput(loader, args.steps)
    batches = iter(loader)

    def run(count: int) -> float:
        synchronize(device)
        start = time.perf_counter()
        for _ in range(count):
            batch = next(batches)
            engine.train_step(
                state, batch, config, stage=stage, text=text, info=info, scaler=scaler
            )
        synchronize(device)
        return time.perf_counter() - start

    state.model.train()
    with conv_implementation(implementation):
        run(args.warmup)
        wall = run(args.steps)
        busy = None
        if device.type == "cuda":
            activities = [torch.profiler.ProfilerActivity.CUDA]
            with torch.profiler.profile(activities=activities) as profiler:
                profiled = run(args.steps)
            busy = gpu_busy_fraction(profiler, profiled)
        else:
            run(args.steps)
    return {
        "seconds_per_step": wall / args.steps,
        "gpu_busy": busy,
        "loader_seconds_per_batch": loader_seconds,
    }


# -- main -------------------------------------------------------------------------------------


def _fmt(value: Optional[float], spec: str) -> str:
    return "n/a" if value is None or value != value else format(value, spec)


def main(argv: Optional[list[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--rooms", type=int, default=8, help="scenes per batch")
    parser.add_argument("--points", type=int, default=200_000, help="surface points per room")
    parser.add_argument("--chunk", type=int, default=20_000, help="fused-feature points a scene")
    parser.add_argument("--backbone", default="MinkUNet18A")
    parser.add_argument("--workers", type=int, default=min(12, os.cpu_count() or 1))
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--skip-old-steps", action="store_true", help="no old-path train steps")
    parser.add_argument("--quick", action="store_true", help="toy sizes (CPU smoke run)")
    parser.add_argument("--json", type=Path, help="also write the results here")
    parser.add_argument("--data", type=Path, help="keep the generated data here")
    args = parser.parse_args(argv)
    if args.quick:
        args.rooms, args.points, args.chunk = 2, 3000, 1000
        args.backbone, args.workers = "MinkUNet14S", min(args.workers, 2)
        args.repeats, args.warmup, args.steps = 1, 1, 1
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print("bench_gpu: skipped, no CUDA device (--device cpu --quick runs it at toy size)")
        return 0
    started = time.perf_counter()
    results: dict[str, Any] = {
        "torch": torch.__version__,
        "python": platform.python_version(),
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "args": {k: str(v) for k, v in vars(args).items()},
    }
    try:
        import triton

        results["triton"] = triton.__version__
    except ImportError:
        results["triton"] = None
    print(f"bench_gpu: torch {results['torch']}, triton {results['triton']}, {results['device']}")

    with tempfile.TemporaryDirectory() as tmp:
        root = args.data or Path(tmp) / "data"
        t0 = time.perf_counter()
        voxels = make_data(root, args.rooms, args.points, args.chunk)
        results["data"] = {"rooms": args.rooms, "voxels_per_room": voxels}
        print(
            f"data: {args.rooms} rooms, {int(np.mean(voxels))} voxels each at {VOXEL * 100:.0f} cm "
            f"(made in {time.perf_counter() - t0:.1f} s)"
        )
        config = bench_config(args, root, Path(tmp) / "run")
        dtype = engine.amp_dtype(config, device)
        torch.manual_seed(0)
        model = build_model(config).to(device)
        batch = one_batch(config, model, args.rooms)

        maps = bench_maps(batch, model, device, args.repeats)
        results["maps"] = maps
        print(
            f"\nmaps of one batch ({args.backbone}): Rust on CPU {maps['rust_cpu_ms']:.0f} ms, "
            f"torch on {device.type} {maps['torch_device_ms']:.1f} ms "
            f"({maps['rust_cpu_ms'] / maps['torch_device_ms']:.1f}×)"
        )

        network = bench_network(batch, model, device, dtype, args.repeats)
        results["network"] = network
        print(
            f"\nnetwork, {network['voxels']} voxels, {network['forward_gflop']:.1f} GFLOP forward "
            f"in {network['matmuls']} matmuls, autocast {network['mm_dtype']}; torch.mm at the "
            f"same shapes: {network['mm_reference_forward_ms']:.1f} ms forward, "
            f"{network['mm_reference_forward_backward_ms']:.1f} ms forward + backward"
        )
        print(
            f"{'path':<5} {'conv':<6} {'fwd ms':>8} {'f+b ms':>8} {'fwd GF/s':>9} "
            f"{'f+b GF/s':>9} {'fwd mm share':>13} {'f+b mm share':>13} {'peak MiB':>9}"
        )
        for label, row in network["paths"].items():
            print(
                f"{label:<5} {row['implementation']:<6} {row['forward_ms']:>8.1f} "
                f"{row['forward_backward_ms']:>8.1f} {row['forward_gflops']:>9.0f} "
                f"{row['forward_backward_gflops']:>9.0f} {row['forward_mm_share']:>12.0%} "
                f"{row['forward_backward_mm_share']:>12.0%} {_fmt(row['peak_mib'], '>9.0f')}"
            )
        del batch, model
        if device.type == "cuda":
            torch.cuda.empty_cache()

        steps: dict[str, Any] = {}
        cases = [("new", 1), ("new", 2)]
        if not args.skip_old_steps:
            cases.insert(0, ("old", 1))
        print(
            f"\ntrain steps, batch {args.rooms}, {args.workers} loader workers "
            f"({args.steps} steps after {args.warmup})"
        )
        print(f"{'path':<5} {'stage':>5} {'s/step':>8} {'GPU busy':>9} {'loader s/batch':>15}")
        for label, stage in cases:
            implementation, where = next((i, w) for p, i, w in PATHS if p == label)
            row = bench_steps(
                config,
                args,
                stage=stage,
                implementation=implementation,
                maps_in_workers=where == "workers",
            )
            steps[f"{label}_stage{stage}"] = row
            print(
                f"{label:<5} {stage:>5} {row['seconds_per_step']:>8.3f} "
                f"{_fmt(row['gpu_busy'], '>9.0%')} {row['loader_seconds_per_batch']:>15.3f}"
            )
            if device.type == "cuda":
                torch.cuda.empty_cache()
        results["steps"] = steps
        ratio = steps["new_stage2"]["seconds_per_step"] / steps["new_stage1"]["seconds_per_step"]
        results["stage2_over_stage1"] = ratio
        print(f"stage 2 / stage 1 step (new path): {ratio:.2f}×")
    results["seconds"] = time.perf_counter() - started
    print(f"\nbench_gpu: {results['seconds']:.0f} s in all")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        tmp_json = args.json.with_suffix(".tmp")
        tmp_json.write_text(json.dumps(results, indent=2))
        os.replace(tmp_json, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
