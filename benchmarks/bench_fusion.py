"""Project + fuse benchmark: ggsd (Rust) vs a vectorised NumPy implementation of the same
algorithm, on the same inputs in the same run; and mesh depth rendering.

    python benchmarks/bench_fusion.py [--views 50] [--points 200000] [--channels 512]

Inputs (seeded, generated here): a 6 × 5 × 3 m furnished room tessellated into ~100k triangles,
points sampled on it, cameras inside it; depth rendered from the mesh with ggsd (ScanNet-like
uint16 mm at 240×320, ScanNet intrinsics scaled); 240×320 feature maps (a pool of distinct random
maps cycled over the views, to keep memory bounded). Both implementations use OpenScene's ScanNet
settings (0.25·D occlusion test, 10-pixel border, nearest sampling) and must agree.

The headline table uses (C, h, w) maps in their default memory order (channel planes, what the
teachers return). ggsd projects and samples in one pass (``FusionAccumulator.add_view_from_camera``),
gathers the sampled pixels plane by plane in pixel order and adds them to point-major sums; the
floor of that layout is reading the map (at 10k visible points of 76,800 pixels most of its cache
lines hold a sample), so the table also prints the measured memory bandwidth. An extra table,
clearly not the headline, fuses the same maps in channels-last memory ((C, h, w) arrays with
(h, w, C) strides, as a ``torch.channels_last`` model output), where both implementations read
only the sampled pixels' rows; it is compared with NumPy on the same layout and with the
headline NumPy.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import numpy as np

from ggsd import fusion, geom
from ggsd.synthetic.mesh import sample_surface
from ggsd.synthetic.rooms import box_room_mesh, room_cameras

SIZE = (240, 320)


def numpy_fuse(points, views, border=10, rel=0.25, scale=1000.0):
    """OpenScene's fusion, vectorised NumPy.

    Point-major (N, C) sums with ``np.take`` gathers: the fastest NumPy layout measured (about 5×
    faster than channel-major sums with fancy-index scatters).
    """
    n = len(points)
    channels = views[0].features.shape[0]
    sums = np.zeros((n, channels), np.float32)
    counts = np.zeros(n, np.int64)
    homogeneous = np.concatenate([points, np.ones((n, 1))], axis=1)
    for view in views:
        m = view.world_to_camera
        k = view.intrinsics
        cam = homogeneous @ m[:3].T
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.round((k[0, 0] * cam[:, 0] + k[0, 1] * cam[:, 1]) / z + k[0, 2])
            v = np.round(k[1, 1] * cam[:, 1] / z + k[1, 2])
        h, w = view.image_size
        inside = (z > 0) & (u >= border) & (u < w - border) & (v >= border) & (v < h - border)
        idx = np.flatnonzero(inside)
        rows, cols = v[idx].astype(np.int64), u[idx].astype(np.int64)
        d = view.depth[rows, cols].astype(np.float64) / scale
        keep = (d > 0) & (np.abs(z[idx] - d) <= rel * d)
        idx, rows, cols = idx[keep], rows[keep], cols[keep]
        fh, fw = view.features.shape[1:]
        fr = np.minimum(((rows + 0.5) * fh / h).astype(np.int64), fh - 1)
        fc = np.minimum(((cols + 0.5) * fw / w).astype(np.int64), fw - 1)
        if view.features.flags.c_contiguous:
            flat = view.features.reshape(channels, -1)
            sums[idx] += np.take(flat, fr * fw + fc, axis=1).T
        else:
            # Channels-last memory: (h·w, C) rows, a view (no copy); a row gather.
            flat = view.features.transpose(1, 2, 0).reshape(-1, channels)
            sums[idx] += np.take(flat, fr * fw + fc, axis=0)
        counts[idx] += 1
    mask = counts > 0
    return (sums[mask] / counts[mask, None]).astype(np.float16), mask


def memory_bandwidth(nbytes=512 * 2**20, repeats=3):
    """Bytes/s of a large NumPy copy (read + write counted), best of ``repeats``."""
    src = np.ones(nbytes // 4, np.float32)
    dst = np.empty_like(src)
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        np.copyto(dst, src)
        best = min(best, time.perf_counter() - t0)
    return 2 * nbytes / best


def read_bandwidth(threads, nbytes=1 << 30, repeats=3):
    """Bytes/s of reading a large array once (``np.sum`` of ``threads`` parts in threads; NumPy
    releases the GIL in the loop), best of ``repeats``: the rate at which a map can be read."""
    from concurrent.futures import ThreadPoolExecutor

    parts = np.array_split(np.ones(nbytes // 4, np.float32), threads)
    best = np.inf
    with ThreadPoolExecutor(threads) as pool:
        for _ in range(repeats):
            t0 = time.perf_counter()
            list(pool.map(np.sum, parts))
            best = min(best, time.perf_counter() - t0)
    return nbytes / best


def first_touch_rate(nbytes=256 * 2**20):
    """Bytes/s of writing freshly allocated memory (``np.ones``): the kernel zeroes each new page
    on first touch. Both implementations allocate their (N, C) sums fresh for every scene."""
    t0 = time.perf_counter()
    array = np.ones(nbytes // 4, np.float32)
    elapsed = time.perf_counter() - t0
    del array
    return nbytes / elapsed


def timed(fn, repeats, medians=None):
    """The last result of ``repeats`` runs of ``fn`` and the best time (s); the median time is
    appended to ``medians`` when given. As a user's loop over scenes, each run starts while the
    previous result is still held (it is released when the new one replaces it)."""
    times = []
    result = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    if medians is not None:
        medians.append(float(np.median(times)))
    return result, min(times)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--views", type=int, default=50)
    parser.add_argument("--points", type=int, default=200_000)
    parser.add_argument("--channels", type=int, default=512)
    parser.add_argument("--triangles", type=int, default=100_000)
    # 4 × 157 MB: more than this machine's L3, so maps are read from memory as in real use.
    parser.add_argument("--feature-pool", type=int, default=4, help="distinct feature maps")
    # On the development VM the first runs in a process fault in memory the host has not
    # backed yet (34 → 20 → 17 → 16 ms/view over four runs of one session); five runs of each
    # implementation reach the steady state, which the best of them reports.
    parser.add_argument(
        "--repeats",
        type=int,
        default=5,
        help="timed runs of each implementation (the best and the median are reported)",
    )
    args = parser.parse_args()
    # The machine may be shared: say how busy it was (1-, 5-, 15-minute load averages).
    print(f"cores: {os.cpu_count()}; load average before: {os.getloadavg()[0]:.2f}")

    t0 = time.perf_counter()
    vertices, faces = box_room_mesh(args.triangles)
    points = sample_surface(vertices, faces, args.points, np.random.default_rng(1))[0]
    poses = room_cameras(args.views, seed=2)
    k = geom.scale_intrinsics(
        geom.intrinsics_matrix(577.870605, 577.870605, 319.5, 239.5), (480, 640), SIZE
    )
    mesh = geom.MeshRaycaster(vertices, faces)
    rng = np.random.default_rng(3)
    pool = [
        rng.standard_normal((args.channels, *SIZE), dtype=np.float32)
        for _ in range(args.feature_pool)
    ]
    views = []
    for i, pose in enumerate(poses):
        world_to_camera = geom.invert_pose(pose)
        depth = mesh.render_depth(k, world_to_camera, SIZE).depth
        views.append(
            fusion.View(
                pool[i % len(pool)],
                k,
                world_to_camera,
                np.round(depth * 1000).astype(np.uint16),
                SIZE,
            )
        )
    print(
        f"inputs: {len(points):,} points, {mesh.num_triangles:,} triangles, {len(views)} views of "
        f"{args.channels}×{SIZE[0]}×{SIZE[1]} float32 features  [{time.perf_counter() - t0:.1f} s]"
    )

    threads = geom.num_threads()
    medians: list[float] = []
    ours, t_ours = timed(lambda: fusion.fuse(points, views, border=10), args.repeats, medians)
    # GGSD_NUM_THREADS is read at every call: the same code on the calling thread only.
    os.environ["GGSD_NUM_THREADS"] = "1"
    _, t_single = timed(lambda: fusion.fuse(points, views, border=10), args.repeats, medians)
    del os.environ["GGSD_NUM_THREADS"]
    # Timed like ggsd (best of the same number of runs): each run allocates its sums afresh.
    (ref_features, ref_mask), t_numpy = timed(
        lambda: numpy_fuse(points, views), args.repeats, medians
    )
    m_ours, m_single, m_numpy = medians
    assert np.array_equal(ours.feature_mask, ref_mask), "mask differs from the NumPy implementation"
    assert np.allclose(
        ours.features.astype(np.float32), ref_features.astype(np.float32), rtol=2e-3, atol=1e-3
    ), "features differ from the NumPy implementation"

    visible = int(ours.counts.sum())
    feature_bytes = sum(v.features.nbytes for v in views)
    # Minimum traffic: each feature map read once, each visible (point, channel) sum read and
    # written, the output written once.
    traffic = feature_bytes + 8 * visible * args.channels + ours.features.nbytes
    bandwidth = memory_bandwidth()
    reading = read_bandwidth(threads)
    # The floor of any implementation on these (C, h, w) maps: each map read once at the read
    # rate, the sums' and the output's traffic at the copy rate.
    floor = feature_bytes / reading + (traffic - feature_bytes) / bandwidth
    fresh = first_touch_rate()

    print(
        f"seen points: {int(ours.feature_mask.sum()):,} / {len(points):,}; "
        f"{visible / len(views):,.0f} visible points per view"
    )
    print()
    print(
        f"best of {args.repeats} runs each; median: the middle run's ms/view, and its ratio to "
        "NumPy's middle run"
    )
    print(
        f"{'project + fuse':<32}{'time (s)':>10}{'ms/view':>10}{'GB/s':>8}{'vs NumPy':>10}"
        f"{'median':>9}{'vs NumPy':>10}"
    )
    rows = (
        ("NumPy (vectorised, 1 thread)", t_numpy, m_numpy),
        (f"ggsd (Rust, {threads} threads)", t_ours, m_ours),
        ("ggsd (Rust, 1 thread)", t_single, m_single),
    )
    for name, t, median in rows:
        print(
            f"{name:<32}{t:>10.2f}{1e3 * t / len(views):>10.1f}{traffic / t / 1e9:>8.2f}"
            f"{t_numpy / t:>9.1f}×{1e3 * median / len(views):>9.1f}{m_numpy / median:>9.1f}×"
        )
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    print(
        f"memory bandwidth (NumPy copy, read+write): {bandwidth / 1e9:.2f} GB/s; ggsd reaches "
        f"{100 * traffic / min(t_ours, t_single) / bandwidth:.0f}% of it at best "
        f"(traffic {traffic / 1e9:.2f} GB: feature maps once, sums of visible points read+written)"
    )
    print(
        f"floor: the maps read once at {reading / 1e9:.1f} GB/s ({threads}-thread read) and the "
        f"sums and output at the copy rate: {1e3 * floor / len(views):.1f} ms/view, i.e. at most "
        f"{t_numpy / floor:.1f}× NumPy; ggsd ({threads} threads) runs at "
        f"{100 * floor / t_ours:.0f}% of that floor"
    )
    print(
        f"first touch of fresh memory (np.ones, 256 MiB, after the runs): {fresh / 1e9:.2f} GB/s; "
        f"both implementations allocate their {4 * len(points) * args.channels / 1e9:.2f} GB of "
        "sums fresh per run (on a VM this rate varies with the host's page state)"
    )
    print()

    # Extra, not the headline: the same maps in channels-last memory ((h, w, C) row-major, as a
    # torch.channels_last model output), still (C, h, w) arrays; converted once, outside the
    # timings. Both implementations then read only the sampled pixels' rows.
    last_pool = [np.ascontiguousarray(m.transpose(1, 2, 0)).transpose(2, 0, 1) for m in pool]
    last_views = [
        dataclasses.replace(view, features=last_pool[i % len(pool)]) for i, view in enumerate(views)
    ]
    del last_pool
    last, t_last = timed(lambda: fusion.fuse(points, last_views, border=10), args.repeats)
    os.environ["GGSD_NUM_THREADS"] = "1"
    _, t_last_single = timed(lambda: fusion.fuse(points, last_views, border=10), args.repeats)
    del os.environ["GGSD_NUM_THREADS"]
    (last_features, last_mask), t_numpy_last = timed(
        lambda: numpy_fuse(points, last_views), args.repeats
    )
    assert np.array_equal(last.features, ours.features), "channels-last features differ"
    assert np.array_equal(last_mask, ref_mask) and np.array_equal(last_features, ref_features)
    # Minimum traffic: the sampled pixels' rows once, the sums as above, the output.
    last_traffic = 12 * visible * args.channels + ours.features.nbytes
    print(
        "extra: the same maps in channels-last memory ((C, h, w) arrays with (h, w, C) strides, "
        "e.g. torch.channels_last)"
    )
    print(
        f"{'project + fuse, channels-last':<32}{'time (s)':>10}{'ms/view':>10}{'GB/s':>8}"
        f"{'vs NumPy':>10}{'vs NumPy (C,h,w)':>18}"
    )
    rows = (
        ("NumPy (vectorised, 1 thread)", t_numpy_last),
        (f"ggsd (Rust, {threads} threads)", t_last),
        ("ggsd (Rust, 1 thread)", t_last_single),
    )
    for name, t in rows:
        print(
            f"{name:<32}{t:>10.2f}{1e3 * t / len(views):>10.1f}{last_traffic / t / 1e9:>8.2f}"
            f"{t_numpy_last / t:>9.1f}×{t_numpy / t:>17.1f}×"
        )
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    print()

    big = geom.scale_intrinsics(k, SIZE, (480, 640))
    t0 = time.perf_counter()
    mesh = geom.MeshRaycaster(vertices, faces)
    t_build = time.perf_counter() - t0
    renders = 5
    t0 = time.perf_counter()
    hits = 0
    for pose in poses[:renders]:
        hits += int(mesh.render_depth(big, geom.invert_pose(pose), (480, 640)).hit.sum())
    t_render = (time.perf_counter() - t0) / renders
    print(f"render_depth 640×480, {mesh.num_triangles:,} triangles:")
    print(
        f"  BVH build {1e3 * t_build:.1f} ms; {1e3 * t_render:.1f} ms per view "
        f"({hits / renders / (480 * 640):.0%} of rays hit)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
