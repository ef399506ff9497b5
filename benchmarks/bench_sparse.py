"""MinkUNet18A on CPU: kernel maps vs network time, GFLOP/s vs torch.mm, peak memory, spconv peer.

    python benchmarks/bench_sparse.py [--sizes 30000,100000] [--repeats 3] [--no-spconv]
                                      [--backend auto|grouped|loop|stacked]
                                      [--allocator ggsd|system]

Each (size, engine) case runs in a fresh subprocess so that its peak RSS is its own. The scene is
a seeded box room (``ggsd.synthetic.rooms.box_room_cloud``: floor, four walls, two boxes) sampled
at one point per cm² and voxelized at 2 cm; the room is scaled to reach about the requested
voxel count.

``--backend`` picks the sparse convolution's strategy (``ggsd.nn.functional.use_implementation``:
``auto`` = the device's default, on a CPU ``stacked`` = output rows grouped by their set of
offsets, one gather and one deep matmul per chunk of rows; ``grouped`` = offsets grouped by pair
count, one gather/bmm/scatter per group; ``loop`` = one of each per kernel offset).

``--allocator``: ``ggsd`` (default) runs each case as ggsd's own processes run
(``ggsd.allocator.retain_freed_memory``: large blocks from the heap, freed memory reused by the
next step instead of being returned and faulted in again); ``system`` keeps the C library's
defaults, as a user's own script that does not call it.

Columns: ``maps`` = building every kernel map of the network (Rust, ``SparseTensor.precompute``);
``fwd`` / ``fwd+bwd`` = best wall time of the network over the repeats (the machine may be
shared: the best run is the least disturbed one, and the same rule times the torch.mm
reference); GFLOP/s counts the convolution matmuls (2·rows·C_in·C_out per kernel offset;
backward = 2× forward); ``mm GF/s`` = the same machine's
``torch.mm`` GFLOP/s on exactly the network's matmul shapes (contiguous operands, no gather or
scatter), measured in the same run; ``mm2048`` = ``torch.mm`` of two 2048 × 2048 float32
matrices in the same process (same threads, best of the repeats), the machine's dense matmul
rate, and ``fwd/2048`` / ``f+b/2048`` the network's share of it; ``fwd MB`` / ``f+b MB`` = peak RSS growth of the case's
process over its state before the model first ran, after the forward runs / after the training
steps (``sp MB``: spconv's forward). The spconv peer (2.3.8, CPU) runs the same architecture
forward-only, single-threaded, with ggsd also at one thread for that comparison; its CPU
correctness is checked layer-wise (one SubMConv3d with ggsd's weights against ggsd's output, at 1
and 2 threads).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import subprocess
import sys
import time

import numpy as np
import torch

VOXEL = 0.02


#: The room's shape, scaled to reach a voxel count: x, y, z proportions.
ROOM_SHAPE = (1.0, 0.8, 0.45)
#: Surface sampling density: one point per square centimetre (about 4 points per 2 cm voxel).
POINTS_PER_M2 = 1e4


def room_for_voxels(target_voxels: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Seeded box room whose surface holds about ``target_voxels`` 2 cm voxels; points, colours."""
    from ggsd.synthetic.rooms import box_room_area, box_room_cloud

    area = target_voxels * VOXEL**2 * 1.05  # ~1 voxel per 4 cm² of surface
    scale = float(np.sqrt(area / box_room_area(ROOM_SHAPE)))  # area grows with the scale²
    size = (ROOM_SHAPE[0] * scale, ROOM_SHAPE[1] * scale, ROOM_SHAPE[2] * scale)
    room = box_room_cloud(round(area * POINTS_PER_M2), size=size, seed=seed)
    return room.points, room.colors / np.float32(255)


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def best_time(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def mm_reference(matmuls: list[tuple[int, int, int]], repeats: int) -> float:
    """Seconds torch.mm needs for exactly these (rows, in, out) products, contiguous operands."""
    operands = [(torch.randn(r, i), torch.randn(i, o)) for r, i, o in matmuls]
    outs = [torch.empty(r, o) for r, _, o in matmuls]

    def run():
        for (a, b), c in zip(operands, outs):
            torch.mm(a, b, out=c)

    return best_time(run, repeats)


def mm2048_gflops(repeats: int) -> float:
    """GFLOP/s of torch.mm on two 2048 × 2048 float32 matrices (best of the repeats)."""
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    out = torch.empty(2048, 2048)
    return 2 * 2048**3 / 1e9 / best_time(lambda: torch.mm(a, b, out=out), repeats)


def case_ggsd(voxels: int, repeats: int, threads: int, backward: bool, backend: str) -> dict:
    from ggsd.nn import functional

    use = getattr(functional, "use_implementation", None)  # absent before the grouped conv
    if use is None and backend != "auto":
        raise RuntimeError(f"this ggsd has one sparse conv strategy: --backend {backend} unknown")
    with use(backend) if use is not None else contextlib.nullcontext():
        return _case_ggsd(voxels, repeats, threads, backward)


def _case_ggsd(voxels: int, repeats: int, threads: int, backward: bool) -> dict:
    from ggsd.nn import SparseTensor, build_backbone
    from ggsd.nn.functional import count_flops

    if threads != torch.get_num_threads():
        torch.set_num_threads(threads)
    torch.manual_seed(0)
    points, colors = room_for_voxels(voxels)
    model = build_backbone("MinkUNet18A", 3, 512)
    start = time.perf_counter()
    st = SparseTensor.from_points(points, colors, voxel_size=VOXEL)
    voxelize_s = time.perf_counter() - start
    start = time.perf_counter()
    st.precompute(model)
    maps_s = time.perf_counter() - start
    before = rss_mb()
    with count_flops() as counter, torch.no_grad():
        model(st)
    result = {
        "voxels": st.num_sites,
        "points": len(points),
        "voxelize_s": voxelize_s,
        "maps_s": maps_s,
        "flops": counter.flops,
    }
    with torch.no_grad():
        result["fwd_s"] = best_time(lambda: model(st), repeats)
    result["fwd_peak_mb"] = rss_mb() - before
    if backward:

        def step():
            model.zero_grad(set_to_none=True)
            model(st).features.square().mean().backward()

        result["fwdbwd_s"] = best_time(step, repeats)
        result["fwdbwd_peak_mb"] = rss_mb() - before
    result["mm_s"] = mm_reference(counter.matmuls, repeats)
    result["mm2048_gfs"] = mm2048_gflops(repeats)
    return result


def spconv_minkunet18a(in_channels: int, out_channels: int) -> torch.nn.Module:
    """MinkUNet18A built from spconv modules (same layers, widths and kernel maps)."""
    import spconv.pytorch as spconv
    from torch import nn

    planes, layers, init = (32, 64, 128, 256, 128, 128, 96, 96), (2,) * 8, 32

    class Block(nn.Module):
        def __init__(self, cin, cout, key):
            super().__init__()
            self.conv1 = spconv.SubMConv3d(cin, cout, 3, bias=False, indice_key=key)
            self.bn1 = nn.BatchNorm1d(cout)
            self.conv2 = spconv.SubMConv3d(cout, cout, 3, bias=False, indice_key=key)
            self.bn2 = nn.BatchNorm1d(cout)
            self.down = None
            if cin != cout:
                self.down = spconv.SparseSequential(
                    spconv.SubMConv3d(cin, cout, 1, bias=False), nn.BatchNorm1d(cout)
                )

        def forward(self, x):
            out = self.conv1(x)
            out = out.replace_feature(torch.relu(self.bn1(out.features)))
            out = self.conv2(out)
            out = out.replace_feature(self.bn2(out.features))
            res = x if self.down is None else self.down(x)
            return out.replace_feature(torch.relu(out.features + res.features))

    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            self.stem = spconv.SubMConv3d(in_channels, init, 5, bias=False, indice_key="k5")
            self.bn0 = nn.BatchNorm1d(init)
            self.downs, self.dbn, self.enc = nn.ModuleList(), nn.ModuleList(), nn.ModuleList()
            width = init
            for i in range(4):
                self.downs.append(
                    spconv.SparseConv3d(width, width, 2, 2, bias=False, indice_key=f"down{i}")
                )
                self.dbn.append(nn.BatchNorm1d(width))
                blocks = [Block(width, planes[i], f"sub{i + 1}")]
                blocks += [Block(planes[i], planes[i], f"sub{i + 1}") for _ in range(layers[i] - 1)]
                self.enc.append(nn.Sequential(*blocks))
                width = planes[i]
            skips = (planes[2], planes[1], planes[0], init)
            self.ups, self.ubn, self.dec = nn.ModuleList(), nn.ModuleList(), nn.ModuleList()
            for j in range(4):
                p = planes[4 + j]
                self.ups.append(
                    spconv.SparseInverseConv3d(width, p, 2, bias=False, indice_key=f"down{3 - j}")
                )
                self.ubn.append(nn.BatchNorm1d(p))
                key = f"sub{3 - j}" if j < 3 else "sub0"
                blocks = [Block(p + skips[j], p, key)]
                blocks += [Block(p, p, key) for _ in range(layers[4 + j] - 1)]
                self.dec.append(nn.Sequential(*blocks))
                width = p
            self.final = nn.Linear(width, out_channels)

        def forward(self, x):
            out = self.stem(x)
            out = out.replace_feature(torch.relu(self.bn0(out.features)))
            skips = [out]
            for i in range(4):
                out = self.downs[i](out)
                out = out.replace_feature(torch.relu(self.dbn[i](out.features)))
                out = self.enc[i](out)
                skips.append(out)
            for j in range(4):
                out = self.ups[j](out)
                out = out.replace_feature(torch.relu(self.ubn[j](out.features)))
                out = out.replace_feature(torch.cat([out.features, skips[3 - j].features], 1))
                out = self.dec[j](out)
            return self.final(out.features)

    return Net()


def spconv_input(coords: np.ndarray, features: torch.Tensor):
    import spconv.pytorch as spconv

    xyz = coords[:, 1:] - coords[:, 1:].min(axis=0)
    shape = (xyz.max(axis=0) + 1 + 16).tolist()
    indices = torch.from_numpy(np.concatenate([coords[:, :1], xyz], axis=1).astype(np.int32))
    return spconv.SparseConvTensor(features, indices, shape, int(coords[:, 0].max()) + 1)


def spconv_layer_check(st, tries: int = 3) -> dict:
    """Rows where spconv's SubMConv3d (k3, 32 → 32) disagrees with ggsd's, 1 and 2 threads."""
    import spconv.pytorch as spconv

    from ggsd.nn import SparseConv3d

    x = st.replace_features(torch.randn(st.num_sites, 32))
    ours = SparseConv3d(32, 32, 3)
    with torch.no_grad():
        reference = ours(x).features
    layer = spconv.SubMConv3d(32, 32, 3, bias=False, indice_key="check")
    # ggsd (27, in, out) with x fastest → spconv (out, kx, ky, kz, in) for [b, x, y, z] indices.
    weight = ours.weight.detach().reshape(3, 3, 3, 32, 32).permute(4, 2, 1, 0, 3)
    layer.weight.data = weight.contiguous()
    tolerance = 1e-4 * float(reference.abs().max())
    wrong: dict[str, list[int]] = {"1": [], "2": []}
    for threads in (1, 2) * tries:
        torch.set_num_threads(threads)
        with torch.no_grad():
            out = layer(spconv_input(st.coords.numpy(), x.features)).features
        error = (out - reference).abs().amax(dim=1)
        wrong[str(threads)].append(int((error > tolerance).sum()))
    torch.set_num_threads(1)
    return wrong


def case_spconv(voxels: int, repeats: int) -> dict:
    from ggsd.nn import SparseTensor

    torch.set_num_threads(1)
    torch.manual_seed(0)
    points, colors = room_for_voxels(voxels)
    st = SparseTensor.from_points(points, colors, voxel_size=VOXEL)
    net = spconv_minkunet18a(3, 512).eval()
    coords = st.coords.numpy()
    before = rss_mb()
    with torch.no_grad():
        # spconv builds its index pairs inside the forward pass (cached per call by indice_key).
        fwd = best_time(lambda: net(spconv_input(coords, st.features)), repeats)
    result = {"voxels": st.num_sites, "fwd_s": fwd, "fwd_peak_mb": rss_mb() - before}
    result["wrong_rows"] = spconv_layer_check(st)
    try:
        net.train()
        net(spconv_input(coords, st.features)).square().mean().backward()
        result["backward"] = "ok"
    except Exception as err:
        result["backward"] = f"{type(err).__name__}: {str(err).splitlines()[0][:50]}"
    return result


def run_child(args: list[str], repeats: int, backend: str, allocator: str) -> dict:
    command = [sys.executable, __file__, "--repeats", str(repeats), "--backend", backend]
    command += ["--allocator", allocator]
    out = subprocess.run([*command, "--child", *args], capture_output=True, text=True, check=False)
    if out.returncode:
        raise RuntimeError(f"case {args} failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="30000,100000")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-spconv", action="store_true")
    parser.add_argument("--backend", default="auto", choices=("auto", "grouped", "loop", "stacked"))
    parser.add_argument("--allocator", default="ggsd", choices=("ggsd", "system"))
    parser.add_argument("--child", nargs="*")
    args = parser.parse_args()
    if args.child:
        if args.allocator == "ggsd":
            from ggsd.allocator import retain_freed_memory

            if not retain_freed_memory():
                raise RuntimeError("--allocator ggsd: not in effect here (GGSD_MALLOC, no glibc)")
        kind, voxels, threads = args.child[0], int(args.child[1]), int(args.child[2])
        if kind == "ggsd":
            result = case_ggsd(voxels, args.repeats, threads, True, args.backend)
        else:
            result = case_spconv(voxels, args.repeats)
        print(json.dumps(result))
        return 0
    threads = torch.get_num_threads()
    have_spconv = not args.no_spconv
    if have_spconv:
        try:
            import spconv  # noqa: F401
        except ImportError:
            have_spconv = False
    print(
        f"MinkUNet18A (3 → 512), 2 cm voxels, CPU, torch {torch.__version__}, "
        f"{threads} threads (GGSD_NUM_THREADS={os.environ.get('GGSD_NUM_THREADS', 'all')}), "
        f"best of {args.repeats}, load average {os.getloadavg()[0]:.1f}, "
        f"sparse conv backend {args.backend}, allocator {args.allocator}"
    )
    header = (
        f"{'voxels':>7} {'thr':>3} {'maps s':>7} {'fwd s':>7} {'fwd GF/s':>8} "
        f"{'fwd+bwd s':>9} {'f+b GF/s':>8} {'mm GF/s':>8} {'fwd/mm':>6} {'f+b/mm':>6} "
        f"{'mm2048':>6} {'fwd/2048':>8} {'f+b/2048':>8} "
        f"{'fwd MB':>6} {'f+b MB':>6} {'spconv fwd s':>12} {'sp MB':>5} {'ggsd/spconv':>11}"
    )
    print(header)
    print("-" * len(header))
    for size in (int(s) for s in args.sizes.split(",")):
        for t in sorted({threads, 1}, reverse=True):
            r = run_child(["ggsd", str(size), str(t)], args.repeats, args.backend, args.allocator)
            gf = r["flops"] / 1e9
            fwd_gfs = gf / r["fwd_s"]
            mm_gfs = gf / r["mm_s"]
            fb = r.get("fwdbwd_s")
            fb_cols = f"{fb:9.3f} {3 * gf / fb:8.1f}" if fb else f"{'-':>9} {'-':>8}"
            fb_ratio = f"{3 * gf / fb / mm_gfs:6.0%}" if fb else f"{'-':>6}"
            dense = r["mm2048_gfs"]
            fb_dense = f"{3 * gf / fb / dense:8.0%}" if fb else f"{'-':>8}"
            dense_cols = f"{dense:6.0f} {fwd_gfs / dense:8.0%} {fb_dense}"
            sp = ""
            if t == 1 and have_spconv:
                s = run_child(
                    ["spconv", str(size), "1"], args.repeats, args.backend, args.allocator
                )
                sp = f"{s['fwd_s']:12.3f} {s['fwd_peak_mb']:5.0f} {r['fwd_s'] / s['fwd_s']:11.2f}"
                notes = (
                    f"spconv @ {s['voxels']} voxels: backward on CPU -> {s['backward']}; "
                    f"SubMConv3d rows != ggsd, 1 thread {s['wrong_rows']['1']}, "
                    f"2 threads {s['wrong_rows']['2']}"
                )
            print(
                f"{r['voxels']:7d} {t:3d} {r['maps_s']:7.3f} {r['fwd_s']:7.3f} {fwd_gfs:8.1f} "
                f"{fb_cols} {mm_gfs:8.1f} {fwd_gfs / mm_gfs:6.0%} {fb_ratio} {dense_cols} "
                f"{r['fwd_peak_mb']:6.0f} {r['fwdbwd_peak_mb']:6.0f} {sp}"
            )
            if sp:
                print(f"    {notes}")
    print(
        "GFLOP/s count the convolution matmuls (from the kernel maps); 'mm GF/s' times torch.mm "
        "on the same shapes, 'mm2048' on 2048 x 2048 float32 (same process and threads); "
        "fwd+bwd does 3x the forward FLOPs; spconv = same architecture, forward only, 1 thread "
        "(ggsd/spconv < 1: ggsd faster)."
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
