"""The paper's Table 4 on the SYNTHETIC indoor benchmark: 2D fusion projection < pixel-point
distillation < geometry guided distillation < GGSD, with each step's gain, measured in one run.

    python benchmarks/bench_ablation.py [--size benchmark|default|large|smoke] [--seed 0] [--output DIR]

Same code path as `ggsd demo` (the real data writer, fusion, superpoints and training engine). The
default size is the benchmark's: the demo's data (16 train / 8 val rooms of 10k points) with 80
stage-1 epochs per distillation row and 20 stage-2 epochs for GGSD (`ggsd demo --benchmark`);
`--size default` is the 10-minute demo.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ggsd.demo import SIZES, run_demo


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", choices=sorted(SIZES), default="benchmark")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", default="outputs/bench_ablation")
    args = parser.parse_args()
    size = SIZES[args.size]
    result = run_demo(Path(args.output) / args.size, size, seed=args.seed, progress=False)
    print(f"size {args.size}: {size}")
    print(result.table())
    mious = [100 * report.scores.miou for _, report in result.rows]
    ordered = all(a < b for a, b in zip(mious, mious[1:]))
    print(f"ordering fusion < pixel-point < geometry guided < GGSD: {'yes' if ordered else 'NO'}")
    print(f"total time: {result.seconds:.0f} s")


if __name__ == "__main__":
    main()
