"""Voxel hashing and kernel maps: ggsd.geom vs the NumPy path (MinkowskiEngine/OpenScene style)
vs Open3D, all measured in this run on the same clouds.

    python benchmarks/bench_geom.py [--repeats 5] [--only voxelize]

Clouds are generated surface samples of a synthetic room (seeded), not real scans.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from ggsd import geom
from ggsd.synthetic.mesh import sample_surface
from ggsd.synthetic.rooms import box_room_mesh


def generated_room(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) float64 area-uniform samples of the SYNTHETIC 6 × 5 × 3 m box room, metres."""
    return sample_surface(*box_room_mesh(1_000), n, rng)[0]


def best_of(fn, repeats: int) -> float:
    """Best (minimum) wall time in ms over `repeats` runs after one warm-up: on a shared, loaded
    machine the minimum is the run least disturbed by other processes."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return min(times)


def numpy_voxelize(points: np.ndarray, voxel_size: float):
    """The slow NumPy path: floor to integer cells, then np.unique over rows (axis=0)."""
    cells = np.floor(points / voxel_size).astype(np.int32)
    return np.unique(cells, axis=0, return_inverse=True, return_counts=True)


def packed_key_voxelize(points: np.ndarray, voxel_size: float):
    """MinkowskiEngine's ``sparse_quantize`` / OpenScene path: floor, one int64 key per voxel,
    then ``np.unique(return_index, return_inverse)`` on the keys (plus the counts ggsd returns)."""
    cells = np.floor(points / voxel_size).astype(np.int64)
    cells -= cells.min(axis=0)
    dims = cells.max(axis=0) + 1
    keys = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
    return np.unique(keys, return_index=True, return_inverse=True, return_counts=True)


def uniform_box(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) float64 uniform points in the issue's 6.5 × 5.2 × 2.8 m box, metres."""
    return rng.uniform(0.0, [6.5, 5.2, 2.8], size=(n, 3))


def _pack(coords: np.ndarray) -> np.ndarray:
    c = coords.astype(np.int64)
    shift = np.int64(1 << 20)
    return (((c[:, 0] << 21 | (c[:, 1] + shift)) << 21) | (c[:, 2] + shift)) << 21 | (
        c[:, 3] + shift
    )


def numpy_kernel_map(coords: np.ndarray, offsets: np.ndarray):
    """Vectorised reference: sorted packed keys + searchsorted per offset."""
    keys = _pack(coords)
    order = np.argsort(keys)
    sorted_keys = keys[order]
    pairs = []
    for off in offsets:
        q = coords.copy()
        q[:, 1:] += off
        qk = _pack(q)
        pos = np.searchsorted(sorted_keys, qk)
        pos = np.minimum(pos, len(sorted_keys) - 1)
        hit = sorted_keys[pos] == qk
        pairs.append((order[pos[hit]], np.flatnonzero(hit)))
    return pairs


def torch_kernel_map(coords: torch.Tensor, offsets: torch.Tensor):
    """The same algorithm in PyTorch (torch.searchsorted), as a torch-native reference."""
    c = coords.long()
    shift = 1 << 20

    def pack(x: torch.Tensor) -> torch.Tensor:
        return (((x[:, 0] << 21 | (x[:, 1] + shift)) << 21) | (x[:, 2] + shift)) << 21 | (
            x[:, 3] + shift
        )

    keys = pack(c)
    sorted_keys, order = torch.sort(keys)
    pairs = []
    for off in offsets:
        q = c.clone()
        q[:, 1:] += off
        qk = pack(q)
        pos = torch.searchsorted(sorted_keys, qk).clamp_(max=len(sorted_keys) - 1)
        hit = sorted_keys[pos] == qk
        pairs.append((order[pos[hit]], hit.nonzero().squeeze(1)))
    return pairs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--only", choices=("voxelize", "kernel_map"), default=None)
    args = parser.parse_args()
    try:
        import open3d as o3d
    except (ImportError, OSError) as err:
        o3d = None
        print(f"(open3d unavailable: {err})")

    voxel = 0.02
    rng = np.random.default_rng(0)
    print(f"threads: ggsd core {geom.num_threads()}, torch {torch.get_num_threads()}")
    print(
        f"\n## voxelize at {voxel * 100:g} cm (best ms of {args.repeats}; generated clouds; "
        "packed = NumPy packed int64 keys + np.unique(return_index, return_inverse), "
        "axis0 = np.unique(axis=0))"
    )
    header = (
        f"{'cloud':>8} {'dtype':>7} {'points':>9} {'voxels':>9} {'ggsd':>7} {'packed':>7} "
        f"{'axis0':>7} {'open3d':>7} {'packed/ggsd':>12} {'axis0/ggsd':>11} {'o3d/ggsd':>9}"
    )
    print(header)
    clouds = (
        []
        if args.only == "kernel_map"
        else [
            ("box", uniform_box(rng, 200_000)),
            ("room", generated_room(rng, 200_000)),
            ("room", generated_room(rng, 1_000_000)),
        ]
    )
    for name, points64 in clouds:
        for points in (points64, points64.astype(np.float32)):
            v = geom.voxelize(points, voxel)
            # ggsd bins float32 points in float64 (NumPy's float32 division may bin differently).
            unique, _, _ = numpy_voxelize(points.astype(np.float64), voxel)
            assert len(unique) == v.num_voxels
            t_ggsd = best_of(lambda p=points: geom.voxelize(p, voxel), args.repeats)
            t_packed = best_of(lambda p=points: packed_key_voxelize(p, voxel), args.repeats)
            t_np = best_of(lambda p=points: numpy_voxelize(p, voxel), args.repeats)
            t_o3d = float("nan")
            if o3d is not None:
                cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points64))
                t_o3d = best_of(lambda c=cloud: c.voxel_down_sample(voxel), args.repeats)
            print(
                f"{name:>8} {points.dtype.name:>7} {len(points):>9,} {v.num_voxels:>9,} "
                f"{t_ggsd:>7.1f} {t_packed:>7.1f} {t_np:>7.1f} {t_o3d:>7.1f} "
                f"{t_packed / t_ggsd:>11.1f}x {t_np / t_ggsd:>10.1f}x {t_o3d / t_ggsd:>8.1f}x"
            )

    if args.only == "voxelize":
        return
    print("\n## 3x3x3 submanifold kernel map (27 offsets), best ms")
    print(
        f"{'voxels':>9} {'pairs':>10} {'ggsd':>8} {'numpy':>8} {'torch':>8} {'numpy/ggsd':>11} {'torch/ggsd':>11}"
    )
    # ~100k voxels: two generated rooms (one per batch entry) at 2 cm, 70k points each.
    rooms = [generated_room(rng, 70_000) for _ in range(2)]
    batch = np.repeat([0, 1], [len(r) for r in rooms])
    coords = geom.voxelize(np.concatenate(rooms), voxel, batch=batch).batch_coords
    offsets = geom.kernel_offsets(3, 1)
    m = geom.kernel_map(coords)
    ref = numpy_kernel_map(coords, offsets)
    assert sum(len(o) for _, o in ref) == m.num_pairs
    t_ggsd = best_of(lambda: geom.kernel_map(coords), args.repeats)
    t_np = best_of(lambda: numpy_kernel_map(coords, offsets), args.repeats)
    tc, to = torch.from_numpy(coords), torch.from_numpy(offsets).long()
    t_torch = best_of(lambda: torch_kernel_map(tc, to), args.repeats)
    print(
        f"{len(coords):>9,} {m.num_pairs:>10,} {t_ggsd:>8.1f} {t_np:>8.1f} {t_torch:>8.1f} "
        f"{t_np / t_ggsd:>10.1f}x {t_torch / t_ggsd:>10.1f}x"
    )


if __name__ == "__main__":
    main()
