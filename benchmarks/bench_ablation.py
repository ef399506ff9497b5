"""The paper's Table 4 on the SYNTHETIC indoor benchmark: 2D fusion projection < pixel-point
distillation < geometry guided distillation < GGSD, with each step's gain, measured in one run.

    python benchmarks/bench_ablation.py [--size benchmark|default|large|smoke] [--seed 0] [--output DIR]
    python benchmarks/bench_ablation.py --seeds 0 1 2      # each seed, then the mean over seeds

Same code path as `ggsd demo` (the real data writer, fusion, superpoints and training engine). The
default size is the benchmark's: the demo's data (16 train / 8 val rooms of 10k points) with 80
stage-1 epochs per distillation row and 20 stage-2 epochs for GGSD (`ggsd demo --benchmark`);
`--size default` is the 10-minute demo. A seed draws other rooms and another initialisation; one
run's rows move by about ±2 mIoU between seeds, so `--seeds` reports their mean as well.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ggsd.demo import SIZES, DemoResult, run_demo

ORDER = "ordering fusion < pixel-point < geometry guided < GGSD"


def ordered(mious: list[float]) -> bool:
    return all(a < b for a, b in zip(mious, mious[1:]))


def mean_table(results: list[DemoResult]) -> str:
    """The rows' mIoU / mAcc averaged over the seeds' results, with gains and the control."""
    lines = [
        f"mean over {len(results)} seeds",
        f"{'method':<36} {'mIoU':>6} {'mAcc':>6} {'gain':>6}",
    ]
    previous = None
    mious = []
    for index, (name, _) in enumerate(results[0].rows):
        miou = sum(100 * r.rows[index][1].scores.miou for r in results) / len(results)
        macc = sum(100 * r.rows[index][1].scores.macc for r in results) / len(results)
        gain = "" if previous is None else f"{miou - previous:+6.1f}"
        lines.append(f"{name:<36} {miou:6.1f} {macc:6.1f} {gain:>6}")
        previous = miou
        mious.append(miou)
    controls = [r.control for r in results if r.control is not None]
    if len(controls) == len(results):
        control = sum(100 * c.scores.miou for c in controls) / len(controls)
        lines.append(
            f"(control, mean: {control:.1f}; GGSD − control {mious[-1] - control:+.1f} mIoU)"
        )
    lines.append(f"{ORDER} (means): {'yes' if ordered(mious) else 'NO'}")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", choices=sorted(SIZES), default="benchmark")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--seeds", type=int, nargs="+", help="several seeds, then their mean")
    parser.add_argument("--output", default="outputs/bench_ablation")
    args = parser.parse_args()
    size = SIZES[args.size]
    seeds = args.seeds or [args.seed]
    results = []
    for seed in seeds:
        folder = Path(args.output) / args.size
        if args.seeds:
            folder = folder / f"seed_{seed}"
        result = run_demo(folder, size, seed=seed, progress=False)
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
