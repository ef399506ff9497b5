"""The ``ggsd`` command line: ``ggsd <command> --help`` documents each command."""

from __future__ import annotations

import argparse
import sys
import time
from typing import Optional, Sequence

import ggsd


def _demo_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="run the pipeline end to end on a generated (synthetic) scene",
        description="Runs ggsd on a procedurally generated room (synthetic data, no download).",
    )
    p.add_argument("--points", type=int, default=200_000, help="points in the generated room")
    p.add_argument("--voxel-size", type=float, default=0.02, help="voxel edge in metres")
    p.add_argument("--seed", type=int, default=0, help="seed of the generated room")
    p.set_defaults(run=_run_demo)


def _run_demo(args: argparse.Namespace) -> int:
    import numpy as np

    from ggsd import geom

    rng = np.random.default_rng(args.seed)
    points = _generated_room(rng, args.points)
    print(f"synthetic room: {len(points):,} points (seed {args.seed})")
    t0 = time.perf_counter()
    vox = geom.voxelize(points, args.voxel_size)
    t1 = time.perf_counter()
    print(
        f"voxelize @ {args.voxel_size * 100:g} cm: {vox.num_voxels:,} voxels, "
        f"max {int(vox.counts.max())} points/voxel  [{(t1 - t0) * 1e3:.1f} ms]"
    )
    coords, stride = vox.batch_coords, 1
    for level in range(5):
        t0 = time.perf_counter()
        sub = geom.kernel_map(coords, kernel_size=3, tensor_stride=stride)
        t1 = time.perf_counter()
        print(
            f"  stride {stride:2d}: {len(coords):7,} sites, 3x3x3 submanifold map "
            f"{sub.num_pairs:9,} pairs  [{(t1 - t0) * 1e3:6.1f} ms]"
        )
        if level == 4:
            break
        down = geom.kernel_map(coords, kernel_size=2, stride=2, tensor_stride=stride)
        coords, stride = down.out_coords, stride * 2
    print(f"geometry core threads: {geom.num_threads()}")
    return 0


def _generated_room(rng, n: int):
    """Uniform samples on a 6 × 5 × 3 m box room with two boxes on the floor (synthetic)."""
    import numpy as np

    boxes = [((0.0, 0.0, 0.0), (6.0, 5.0, 3.0)), ((1.0, 1.0, 0.0), (2.2, 1.8, 0.75))]
    boxes.append(((3.5, 2.5, 0.0), (4.1, 3.1, 0.9)))
    faces = []
    for lo, hi in boxes:
        lo_a, hi_a = np.array(lo), np.array(hi)
        for axis in range(3):
            for value in (lo_a[axis], hi_a[axis]):
                other = [a for a in range(3) if a != axis]
                area = float(np.prod(hi_a[other] - lo_a[other]))
                faces.append((axis, value, lo_a, hi_a, other, area))
    areas = np.array([f[5] for f in faces])
    per_face = rng.multinomial(n, areas / areas.sum())
    chunks = []
    for (axis, value, lo_a, hi_a, other, _), m in zip(faces, per_face):
        pts = np.empty((m, 3))
        pts[:, axis] = value
        pts[:, other] = rng.uniform(lo_a[other], hi_a[other], size=(m, 2))
        chunks.append(pts)
    return np.concatenate(chunks)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``ggsd`` command."""
    parser = argparse.ArgumentParser(
        prog="ggsd",
        description="Open-vocabulary 3D segmentation by Geometry Guided Self-Distillation.",
    )
    parser.add_argument("--version", action="version", version=f"ggsd {ggsd.__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    _demo_parser(sub)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of ``ggsd`` and ``python -m ggsd``; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not hasattr(args, "run"):
        parser.print_help()
        return 2
    try:
        return int(args.run(args))
    except (ValueError, RuntimeError, OSError) as err:
        print(f"ggsd {args.command}: error: {err}", file=sys.stderr)
        return 1
