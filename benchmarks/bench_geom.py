"""Voxel hashing and kernel maps: ggsd.geom vs the NumPy path (MinkowskiEngine/OpenScene style)
vs Open3D, all measured in this run on the same clouds.

    python benchmarks/bench_geom.py [--repeats 5] [--only voxelize|projection|kernel_map]

Clouds are generated surface samples of a synthetic room (seeded), not real scans.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from ggsd import geom
from ggsd.synthetic.mesh import sample_surface
from ggsd.synthetic.rooms import box_room_mesh, room_cameras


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


def load_average() -> str:
    """The 1-minute load average (Linux), to print beside timings."""
    try:
        with open("/proc/loadavg") as f:
            return f.read().split()[0]
    except OSError:
        return "n/a"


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


def openscene_mapping(points, intrinsics, world_to_camera, depth, border=10, rel=0.25):
    """OpenScene's ``PointCloudToImageMapper.compute_mapping``, vectorised NumPy (written anew):
    homogeneous matmul, pinhole, ``np.round``, border cut, ``|D − z| ≤ rel·D`` on float depth in
    metres. Returns the (N, 3) int64 ``[row, col, visible]`` mapping it returns; ggsd's rule adds
    ``z > 0`` and ``D > 0`` (0 = no depth), which this copy applies too so that both agree."""
    homogeneous = np.concatenate([points, np.ones((len(points), 1))], axis=1).T
    p = world_to_camera @ homogeneous
    with np.errstate(divide="ignore", invalid="ignore"):
        p[0] = (p[0] * intrinsics[0, 0]) / p[2] + intrinsics[0, 2]
        p[1] = (p[1] * intrinsics[1, 1]) / p[2] + intrinsics[1, 2]
    pi = np.round(p).astype(np.int64)
    h, w = depth.shape
    inside = (pi[0] >= border) & (pi[1] >= border) & (pi[0] < w - border) & (pi[1] < h - border)
    inside &= p[2] > 0
    d = depth[pi[1][inside], pi[0][inside]]
    inside[inside] = (d > 0) & (np.abs(d - p[2][inside]) <= rel * d)
    mapping = np.zeros((3, len(points)), dtype=np.int64)
    mapping[0][inside] = pi[1][inside]
    mapping[1][inside] = pi[0][inside]
    mapping[2][inside] = 1
    return mapping.T


def bench_projection(rng: np.random.Generator, repeats: int, views: int, n: int) -> None:
    """``views`` views × ``n`` points of a generated room, projected one view at a time."""
    size = (240, 320)
    vertices, faces = box_room_mesh(20_000)
    points = sample_surface(vertices, faces, n, rng)[0]
    k = geom.scale_intrinsics(
        geom.intrinsics_matrix(577.870605, 577.870605, 319.5, 239.5), (480, 640), size
    )
    mesh = geom.MeshRaycaster(vertices, faces)
    cams = []
    for pose in room_cameras(views, seed=2):
        w2c = geom.invert_pose(pose)
        # Millimetre depth in metres, as OpenScene reads it (uint16 / depth_scale).
        depth = np.round(mesh.render_depth(k, w2c, size).depth * 1000).astype(np.float32) / 1000
        cams.append((w2c, depth))

    def full():
        return [geom.project_points(points, k, w2c, size, depth=d, border=10) for w2c, d in cams]

    def compact():
        return [
            geom.project_visible_points(points, k, w2c, size, depth=d, border=10) for w2c, d in cams
        ]

    def mapper():
        return [openscene_mapping(points, k, w2c, d) for w2c, d in cams]

    seen = 0
    for f, c, m in zip(full(), compact(), mapper()):
        assert np.array_equal(f.visible, m[:, 2] == 1)
        assert np.array_equal(c.indices, np.flatnonzero(m[:, 2]))
        assert np.array_equal(c.pixels, m[c.indices, :2])
        seen += c.num_visible
    t_full, t_compact, t_np = (best_of(fn, repeats) for fn in (full, compact, mapper))
    print(
        f"\n## project_points per view: {views} views × {n:,} points of a generated room, "
        f"{size[0]}×{size[1]} depth, border 10 (best ms of {repeats} for all views; "
        f"{seen / views:,.0f} visible per view)"
    )
    print(f"{'form':<40}{'ms':>9}{'ms/view':>9}{'numpy/ggsd':>12}")
    print(f"{'OpenScene mapper (NumPy)':<40}{t_np:>9.1f}{t_np / views:>9.2f}{1.0:>11.1f}x")
    print(
        f"{'project_points (N-row outputs)':<40}{t_full:>9.1f}{t_full / views:>9.2f}"
        f"{t_np / t_full:>11.1f}x"
    )
    print(
        f"{'project_visible_points (V rows, int32)':<40}{t_compact:>9.1f}"
        f"{t_compact / views:>9.2f}{t_np / t_compact:>11.1f}x"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--only", choices=("voxelize", "projection", "kernel_map"), default=None)
    parser.add_argument("--views", type=int, default=50)
    args = parser.parse_args()
    try:
        import open3d as o3d
    except (ImportError, OSError) as err:
        o3d = None
        print(f"(open3d unavailable: {err})")

    voxel = 0.02
    rng = np.random.default_rng(0)
    print(
        f"threads: ggsd core {geom.num_threads()}, torch {torch.get_num_threads()}; "
        f"load average {load_average()}"
    )
    run_voxelize = args.only in (None, "voxelize")
    if run_voxelize:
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
        if not run_voxelize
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
    if run_voxelize:
        print(f"(load average {load_average()} after the voxelize table)")

    if args.only in (None, "projection"):
        bench_projection(rng, args.repeats, args.views, 200_000)
    if args.only not in (None, "kernel_map"):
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
