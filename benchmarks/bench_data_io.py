"""Data benchmark: SYNTHETIC scene generation and OpenScene-layout I/O.

Prints one table: milliseconds per scene for generating SYNTHETIC indoor / outdoor scenes, writing
them in the OpenScene layout, and reading them back with ggsd's safe loader, against the reference
measured in the same run: plain ``torch.load(weights_only=False)`` (what OpenScene does, and what
the safe loader must not be much slower than).

Run: ``python benchmarks/bench_data_io.py [--scenes 20]``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from ggsd.data import openscene as O
from ggsd.synthetic.rooms import generate_indoor_scene
from ggsd.synthetic.streets import generate_outdoor_scene


def _time(fn, repeat: int) -> float:
    start = time.perf_counter()
    for i in range(repeat):
        fn(i)
    return (time.perf_counter() - start) / repeat * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--scenes", type=int, default=20)
    parser.add_argument("--points", type=int, default=200_000)
    args = parser.parse_args()
    n = args.scenes
    rows = []
    indoor = _time(lambda i: generate_indoor_scene(i, args.points), n)
    rows.append(("generate indoor (SYNTHETIC)", indoor, None))
    # One sweep of the default 32-beam LiDAR (~35k returns; the sensor sets the count).
    outdoor = _time(lambda i: generate_outdoor_scene(i), max(n // 4, 1))
    rows.append(("generate outdoor (SYNTHETIC)", outdoor, None))
    scenes = [generate_indoor_scene(i, args.points).to_scene() for i in range(n)]
    rng = np.random.default_rng(0)
    masks = [rng.random(args.points) < 0.6 for _ in range(n)]
    feats = [rng.normal(size=(int(m.sum()), 512)).astype(np.float16) for m in masks]
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        pths = [root / f"s{i}.pth" for i in range(n)]
        pts = [root / f"s{i}_0.pt" for i in range(n)]
        rows.append(
            ("write 3D .pth", _time(lambda i: O.write_scene_3d(pths[i], scenes[i]), n), None)
        )
        rows.append(
            ("write features .pt (512-d)",
             _time(lambda i: O.write_fused_features(pts[i], feats[i], masks[i]), n), None)
        )  # fmt: skip
        ref_3d = _time(lambda i: torch.load(pths[i], weights_only=False), n)
        ours_3d = _time(lambda i: O.read_scene_3d(pths[i]), n)
        rows.append(("read 3D .pth: torch.load(weights_only=False)", ref_3d, None))
        rows.append(("read 3D .pth: ggsd read_scene_3d (safe)", ours_3d, ours_3d / ref_3d))
        ref_f = _time(lambda i: torch.load(pts[i], weights_only=False), n)
        ours_f = _time(lambda i: O.read_fused_features(pts[i], args.points), n)
        rows.append(("read features: torch.load(weights_only=False)", ref_f, None))
        rows.append(("read features: ggsd read_fused_features", ours_f, ours_f / ref_f))
    print(f"SYNTHETIC scenes: {n}, {args.points} points each, torch {torch.__version__}")
    print(f"{'step':<48} {'ms/scene':>10} {'vs reference':>13}")
    for name, ms, ratio in rows:
        print(f"{name:<48} {ms:>10.1f} {'' if ratio is None else f'{ratio:.2f}x':>13}")


if __name__ == "__main__":
    main()
