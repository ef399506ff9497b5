"""The paper's Table 4 on the SYNTHETIC indoor benchmark: 2D fusion projection < pixel-point
distillation < geometry guided distillation < GGSD, with each step's gain, measured in one run.

    python benchmarks/bench_ablation.py [--size default|large|smoke] [--seed 0] [--output DIR]

Same code path as `ggsd demo` (the real data writer, fusion, superpoints and training engine).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ggsd.demo import SIZES, run_demo


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", choices=sorted(SIZES), default="default")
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
