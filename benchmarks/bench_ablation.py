"""The paper's Table 4 on the SYNTHETIC indoor benchmark: 2D fusion projection < pixel-point
distillation < geometry guided distillation < GGSD, with each step's gain, measured in one run.

    python benchmarks/bench_ablation.py [--size benchmark|default|large|smoke] [--seed 0] [--output DIR]
    python benchmarks/bench_ablation.py --seeds 0 1 2      # each seed, then the mean over seeds
    python benchmarks/bench_ablation.py --seeds 0 1 2 3 4 --resume   # reuses the finished seeds

Same code path as `ggsd demo` (the real data writer, fusion, superpoints and training engine). The
default size is the benchmark's (`ggsd demo --benchmark`): 16 training rooms of 10k points, the
packaged config's schedule, 80 stage-1 epochs per distillation row and 20 stage-2 epochs for GGSD,
scored on 32 validation rooms; `--size default` is the 10-minute demo (32 training rooms, 15 + 5
epochs, its own schedule, 8 validation rooms). A seed draws other rooms and another
initialisation; one run's steps move by a few mIoU between seeds, so `--seeds` reports their mean
and each step's paired gain with its standard error.
"""

from __future__ import annotations

import argparse
import math
import statistics
from pathlib import Path

from ggsd.demo import SIZES, DemoResult, run_demo

ORDER = "ordering fusion < pixel-point < geometry guided < GGSD"


def ordered(mious: list[float]) -> bool:
    return all(a < b for a, b in zip(mious, mious[1:]))


def _paired(steps: list[float]) -> tuple[str, int]:
    """``mean ± standard error`` of per-seed gains (no error for one seed) and how many are > 0."""
    mean = statistics.fmean(steps)
    spread = f"{mean:+5.1f}"
    if len(steps) > 1:
        spread += f" ± {statistics.stdev(steps) / math.sqrt(len(steps)):.1f}"
    return spread, sum(step > 0 for step in steps)


def mean_table(results: list[DemoResult]) -> str:
    """The rows' mIoU / mAcc averaged over the seeds' results, with gains and the control.

    Each step's gain is also given per seed (the same rooms and initialisation for both rows) as
    mean ± standard error of the paired differences, and how many seeds it was positive on.
    """
    n = len(results)
    lines = [
        f"mean over {n} seeds",
        f"{'method':<36} {'mIoU':>6} {'mAcc':>6} {'gain':>6}   {'paired gain':>12} {'> 0':>5}",
    ]
    per_seed = [[100 * report.scores.miou for _, report in r.rows] for r in results]
    mious = []
    for index, (name, _) in enumerate(results[0].rows):
        miou = statistics.fmean(row[index] for row in per_seed)
        macc = statistics.fmean(100 * r.rows[index][1].scores.macc for r in results)
        line = f"{name:<36} {miou:6.1f} {macc:6.1f}"
        if index:
            spread, wins = _paired([row[index] - row[index - 1] for row in per_seed])
            line += f" {miou - mious[-1]:+6.1f}   {spread:>12} {wins:>2}/{n}"
        lines.append(line)
        mious.append(miou)
    controls = [r.control for r in results if r.control is not None]
    if len(controls) == n:
        control = [100 * c.scores.miou for c in controls]
        spread, wins = _paired([row[-1] - c for row, c in zip(per_seed, control)])
        lines.append(
            f"(control, mean: {statistics.fmean(control):.1f}; GGSD − control "
            f"{spread} mIoU, > 0 on {wins}/{n} seeds)"
        )
    lines.append(f"{ORDER} (means): {'yes' if ordered(mious) else 'NO'}")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", choices=sorted(SIZES), default="benchmark")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--seeds", type=int, nargs="+", help="several seeds, then their mean")
    parser.add_argument("--output", default="outputs/bench_ablation")
    parser.add_argument(
        "--resume",
        action="store_true",
        help="keep the finished or killed runs in OUTPUT that have the same config and data",
    )
    args = parser.parse_args()
    size = SIZES[args.size]
    seeds = args.seeds or [args.seed]
    results = []
    for seed in seeds:
        folder = Path(args.output) / args.size
        if args.seeds:
            folder = folder / f"seed_{seed}"
        result = run_demo(folder, size, seed=seed, progress=False, resume=args.resume)
        results.append(result)
        print(f"size {args.size}: {size}; seed {seed}")
        print(result.table())
        mious = [100 * report.scores.miou for _, report in result.rows]
        print(f"{ORDER}: {'yes' if ordered(mious) else 'NO'}")
        print(f"{'time' if args.seeds else 'total time'}: {result.seconds:.0f} s", flush=True)
    if len(results) > 1:
        print()
        print(mean_table(results))
        print(f"total time: {sum(r.seconds for r in results):.0f} s")


if __name__ == "__main__":
    main()
