"""The ``ggsd`` command line: ``ggsd <command> --help`` documents each command."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

import ggsd
from ggsd.allocator import retain_freed_memory


def _positive_int(text: str) -> int:
    """An int >= 1, for argparse (which names the option in its error)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _demo_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="the whole method on a generated SYNTHETIC benchmark, on CPU",
        description="Writes a synthetic indoor dataset (generated rooms, simulated 2D teacher), "
        "trains pixel-point distillation, geometry guided distillation and GGSD with the real "
        "engine, evaluates them and prints the ablation table. Nothing is downloaded.",
    )
    group = p.add_mutually_exclusive_group()
    group.add_argument("--smoke", action="store_true", help="a tiny run (about a minute)")
    group.add_argument(
        "--benchmark",
        action="store_true",
        help="the synthetic indoor benchmark: 16 training rooms, 80 + 20 epochs, 32 "
        "validation rooms, the packaged config's schedule (~22 minutes)",
    )
    group.add_argument("--large", action="store_true", help="a bigger run (tens of minutes)")
    p.add_argument("--output", default="outputs/demo", help="folder for data, runs and pictures")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fresh", action="store_true", help="regenerate the data even if present")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the runs of an earlier (killed) demo in OUTPUT that have this config",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(run=_run_demo)


def _run_demo(args: argparse.Namespace) -> int:
    from ggsd.demo import SIZES, run_demo

    name = (
        "smoke"
        if args.smoke
        else "benchmark"
        if args.benchmark
        else "large"
        if args.large
        else None
    )
    size = SIZES[name or "default"]
    result = run_demo(
        Path(args.output),
        size,
        seed=args.seed,
        progress=not args.quiet,
        reuse_data=not args.fresh,
        resume=args.resume,
    )
    print()
    print(result.table())
    print(f"\nruns, checkpoints and eval files: {result.output_dir / 'runs'}")
    for path in result.pictures:
        print(f"picture: {path}")
    print(f"total time: {result.seconds:.0f} s")
    return 0


def _synthetic_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "synthetic",
        help="write a generated SYNTHETIC dataset in the OpenScene layout",
        description="Writes generated scenes, a simulated 2D teacher fused onto them and their "
        "superpoints under OUTPUT in the OpenScene layout: indoor rooms (ScanNet style, "
        "configs/synthetic_indoor.toml) or outdoor streets with a ray-cast 32-beam LiDAR sweep "
        "and six cameras (nuScenes style, configs/synthetic_outdoor.toml). Nothing is "
        "downloaded; everything written is synthetic.",
    )
    p.add_argument("kind", choices=("indoor", "outdoor"))
    p.add_argument("output", help="dataset root to write")
    p.add_argument("--train-scenes", type=_positive_int, default=16)
    p.add_argument("--val-scenes", type=_positive_int, default=4)
    p.add_argument("--points", type=_positive_int, default=20_000, help="indoor: points per room")
    p.add_argument(
        "--azimuth-steps",
        type=_positive_int,
        default=1080,
        help="outdoor: LiDAR firings per revolution",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=_run_synthetic)


def _run_synthetic(args: argparse.Namespace) -> int:
    import time

    from ggsd.text import MiniLMTextEncoder

    start = time.perf_counter()
    common: dict[str, Any] = {
        "train_scenes": args.train_scenes,
        "val_scenes": args.val_scenes,
        "seed": args.seed,
        "progress": not args.quiet,
    }
    if args.kind == "indoor":
        from ggsd.synthetic.dataset import write_synthetic_dataset

        written = write_synthetic_dataset(
            args.output, MiniLMTextEncoder(), num_points=args.points, **common
        )
    else:
        from ggsd.synthetic.dataset import write_synthetic_outdoor_dataset
        from ggsd.synthetic.lidar import LidarSpec

        lidar = LidarSpec(azimuth_steps=args.azimuth_steps)
        written = write_synthetic_outdoor_dataset(
            args.output, MiniLMTextEncoder(), lidar=lidar, **common
        )
    print(
        f"SYNTHETIC {args.kind}: {len(written.train)} train + {len(written.val)} val scenes in "
        f"{written.root}, teacher coverage {100 * written.coverage:.1f}% of the points, "
        f"{time.perf_counter() - start:.1f} s"
    )
    config = f"configs/synthetic_{args.kind}.toml"
    print(f'train: ggsd train --config {config} --set data.root="{written.root}"')
    return 0


def _config_args(p: argparse.ArgumentParser, required: bool = True) -> None:
    p.add_argument(
        "--config",
        required=required,
        help="experiment TOML file (see configs/); without it the defaults",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value, e.g. --set train.lr=1e-4 (repeatable)",
    )


def _train_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train a GGSD model (stage 1 + stage 2)",
        description="Two-stage GGSD training. Multi-GPU / multi-node: "
        "torchrun --nproc_per_node=N -m ggsd train --config ...",
    )
    _config_args(p, required=False)
    p.add_argument("--resume", action="store_true", help="continue from <output_dir>/checkpoints")
    p.add_argument("--no-eval", action="store_true", help="skip the validation at the end")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(run=_run_train)


def _run_train(args: argparse.Namespace) -> int:
    from ggsd.config import load_config
    from ggsd.eval.evaluate import evaluate
    from ggsd.train.engine import train

    config = load_config(args.config, args.overrides)

    def validate(model: Any, cfg: Any) -> dict[str, float]:
        report = evaluate(model, cfg, progress=not args.quiet)
        print(report.table())
        report.write(cfg.experiment.output_dir, "eval_val")
        return {"val_miou": report.scores.miou, "val_macc": report.scores.macc}

    result = train(
        config,
        resume=args.resume,
        progress=not args.quiet,
        evaluate_fn=None if args.no_eval else validate,
        on_epoch_end=None
        if os.environ.get("RANK", "0") != "0"
        else lambda epoch, m: print(
            f"epoch {epoch}: " + ", ".join(f"{k} {v:.4g}" for k, v in m.items())
        ),
    )
    if os.environ.get("RANK", "0") == "0":
        print(f"checkpoint: {result.checkpoint}")
    return 0


def _eval_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="mIoU / mAcc of a checkpoint (or of the 2D teacher)")
    p.add_argument("--checkpoint", help="checkpoint of ggsd train (not needed for --mode fusion)")
    _config_args(p, required=False)
    p.add_argument("--mode", choices=("distill", "fusion", "ensemble"), help="default: eval.mode")
    p.add_argument("--split", help="default: eval.split")
    p.add_argument(
        "--tta", type=_positive_int, help="test-time augmentation passes >= 1 (default: eval.tta)"
    )
    p.add_argument(
        "--unseen",
        choices=("miss", "skip"),
        help="fusion mode: points no view sees count as wrong (miss, OpenScene's) or are "
        "skipped (default: eval.unseen)",
    )
    p.add_argument("--weights", choices=("model", "ema"), default="model")
    p.add_argument("--output", help="folder for eval.json / eval.csv (default: the run folder)")
    p.set_defaults(run=_run_eval)


def _run_eval(args: argparse.Namespace) -> int:
    from ggsd.config import config_from_dict, load_config
    from ggsd.eval.evaluate import evaluate
    from ggsd.train.checkpoint import load_model

    model = None
    if args.checkpoint:
        model, config = load_model(args.checkpoint, weights=args.weights)
        if args.config or args.overrides:
            from ggsd.config import config_to_dict

            base = (
                config_to_dict(load_config(args.config)) if args.config else config_to_dict(config)
            )
            config = config_from_dict(base, args.overrides)
    elif args.mode == "fusion":
        config = load_config(args.config, args.overrides)
    else:
        raise ValueError("--checkpoint is required unless --mode fusion")
    report = evaluate(
        model, config, split=args.split, mode=args.mode, tta=args.tta, unseen=args.unseen
    )
    print(report.table())
    out = args.output or config.experiment.output_dir
    paths = report.write(out, f"eval_{report.mode}_{report.split}")
    print("wrote " + ", ".join(str(p) for p in paths))
    return 0


def _predict_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("predict", help="label a point cloud or mesh with any list of words")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--labels", required=True, help='comma-separated words, e.g. "chair,table,lamp"')
    p.add_argument("--output", help="output stem (default: next to INPUT)")
    p.add_argument("--tta", type=_positive_int, default=1, help="test-time augmentation passes")
    p.add_argument("--weights", choices=("model", "ema"), default="model")
    p.add_argument("input", help="point cloud or mesh (.ply; other formats through Open3D)")
    p.set_defaults(run=_run_predict)


def _run_predict(args: argparse.Namespace) -> int:
    from ggsd.data.scannet import read_point_cloud
    from ggsd.predict import Segmenter, save_segmentation

    names = [n.strip() for n in args.labels.split(",") if n.strip()]
    scene = read_point_cloud(args.input)
    seg = Segmenter.from_checkpoint(args.checkpoint, weights=args.weights)
    result = seg.segment(scene.points, names, colors=scene.colors, tta=args.tta)
    stem = args.output or str(Path(args.input).with_suffix("")) + "_ggsd"
    for path in save_segmentation(stem, scene.points, result):
        print(f"wrote {path}")
    counts = np.bincount(result.labels, minlength=len(names))
    for name, count in zip(names, counts):
        print(f"  {name:<24} {count:>9,} points ({100 * count / len(result.labels):.1f}%)")
    return 0


def _query_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("query", help="similarity heat-map of a point cloud to a text query")
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--output", help="output stem (default: next to INPUT)")
    p.add_argument("--weights", choices=("model", "ema"), default="model")
    p.add_argument("text", help='the query, e.g. "a red chair"')
    p.add_argument("input", help="point cloud or mesh")
    p.set_defaults(run=_run_query)


def _run_query(args: argparse.Namespace) -> int:
    from ggsd.data.scannet import read_point_cloud
    from ggsd.predict import Segmenter, save_heatmap

    scene = read_point_cloud(args.input)
    seg = Segmenter.from_checkpoint(args.checkpoint, weights=args.weights)
    scores = seg.query(scene.points, args.text, colors=scene.colors)
    stem = args.output or str(Path(args.input).with_suffix("")) + "_query"
    for path in save_heatmap(stem, scene.points, scores, args.text):
        print(f"wrote {path}")
    print(f"similarity: min {scores.min():.3f}, mean {scores.mean():.3f}, max {scores.max():.3f}")
    return 0


def _prepare_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "prepare",
        help="compute superpoints (and fused 2D features) per scene, resumable",
        description="Writes <output>/<dataset>_superpoints/<scene>.pt (and, with --frames and "
        "--features or --extractor, <output>/<dataset>_multiview_<teacher>/<scene>_<k>.pt) for "
        "every scene of an OpenScene-layout dataset, or of a user's scan file / folder of scans "
        "(also written as <output>/<dataset>_3d/<split>/<scene>.pth). Scenes whose outputs exist "
        "are skipped, so a killed run resumes.",
    )
    p.add_argument("input", help="dataset root, or a scan file (.ply, mesh, …) or folder of scans")
    p.add_argument("--dataset", help="dataset prefix (scannet, nuscenes, …); default: custom scans")
    p.add_argument("--splits", default="train,val", help="comma-separated splits (dataset root)")
    p.add_argument("--split", default="train", help="split of user scans")
    p.add_argument("--output", help="output root (default: the dataset root; required for scans)")
    p.add_argument("--superpoints", choices=("vccs", "outdoor", "none"), default="vccs")
    from ggsd.prepare.options import SuperpointOptions  # its defaults: geom's, the paper's

    for flag, what in (
        ("voxel-size", "VCCS voxel"),
        ("seed-spacing", "VCCS seeds"),
        ("search-radius", "VCCS radius"),
        ("plane-threshold", "outdoor RANSAC"),
        ("cluster-radius", "outdoor clusters"),
    ):
        default = getattr(SuperpointOptions, flag.replace("-", "_"))
        p.add_argument(f"--{flag}", type=float, default=default, help=f"{what}, m ({default})")
    p.add_argument("--adjacency-radius", type=float, help="VCCS centroid links, m (default 26-nbr)")
    p.add_argument("--frames", help="RGB-D frames: <frames>/<scene>/{color,depth,pose}")
    p.add_argument("--features", help="precomputed maps <features>/<scene>/<frame>.npy|.pt")
    p.add_argument("--extractor", help="2D teacher as module:factory (returns a FeatureExtractor)")
    p.add_argument("--teacher", help="feature folder suffix: <dataset>_multiview_<teacher>")
    _prepare_fusion_args(p)
    p.add_argument("--chunk-points", type=int, help="split train features into ~N-point chunks")
    p.add_argument("--seed", type=int, default=0, help="seed of the feature chunks")
    p.add_argument("--shard", default="0/1", help="I/N: this machine's share of the scenes")
    p.add_argument("--workers", type=int, help="worker processes (default min(2, cpus))")
    p.add_argument("--overwrite", action="store_true", help="recompute finished scenes")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=_run_prepare)


def _prepare_fusion_args(p: argparse.ArgumentParser) -> None:
    from ggsd.prepare.options import FUSION_PRESETS, setting_parser

    p.add_argument(
        "--fusion-preset",
        choices=sorted(FUSION_PRESETS),
        help="fusion constants (default: the --dataset's: scannet, matterport, nuscenes; "
        "scannet otherwise); the flags below override single values",
    )
    preset = " (default: the preset's)"
    p.add_argument(
        "--frame-step",
        type=setting_parser("frame_step"),
        help="every k-th frame: ScanNet 20, Matterport / nuScenes 1" + preset,
    )
    p.add_argument(
        "--depth-scale",
        type=setting_parser("depth_scale"),
        help="depth units per metre: ScanNet 1000, Matterport 4000" + preset,
    )
    p.add_argument(
        "--relative-depth-tolerance",
        type=setting_parser("relative_depth_tolerance"),
        help="occlusion tolerance, fraction of the depth: ScanNet 0.25 (OpenScene; "
        "the paper says 0.2: --fusion-preset scannet_paper), Matterport 0.02" + preset,
    )
    p.add_argument(
        "--border",
        type=setting_parser("border"),
        help="pixels cut at each image edge: 10, nuScenes 5" + preset,
    )
    p.add_argument(
        "--use-depth",
        action=argparse.BooleanOptionalAction,
        help="occlusion test with the depth images (nuScenes: no)" + preset,
    )


def _run_prepare(args: argparse.Namespace) -> int:
    from ggsd.prepare import parse_shard, prepare_dataset, prepare_scans

    shard = parse_shard(args.shard)
    options: dict[str, Any] = {
        "voxel_size": args.voxel_size,
        "seed_spacing": args.seed_spacing,
        "search_radius": args.search_radius,
        "adjacency_radius": args.adjacency_radius,
        "plane_threshold": args.plane_threshold,
        "cluster_radius": args.cluster_radius,
        "frame_step": args.frame_step,  # fusion settings: None keeps the dataset's preset
        "depth_scale": args.depth_scale,
        "relative_depth_tolerance": args.relative_depth_tolerance,
        "border": args.border,
        "use_depth": args.use_depth,
        "chunk_points": args.chunk_points,
        "seed": args.seed,
    }
    common: dict[str, Any] = {
        "superpoints": args.superpoints,
        "frames": args.frames,
        "extractor": args.extractor,
        "features": args.features,
        "teacher": args.teacher,
        "fusion_preset": args.fusion_preset,
        "shard": shard,
        "workers": args.workers,
        "overwrite": args.overwrite,
        "progress": not args.quiet,
    }
    source = Path(args.input)
    if not source.exists():
        raise FileNotFoundError(f"input: {source}: no such file or folder")
    if source.is_dir() and args.dataset and (source / f"{args.dataset}_3d").is_dir():
        splits = [s.strip() for s in args.splits.split(",") if s.strip()]
        summary = prepare_dataset(
            source, args.dataset, splits=splits, output=args.output, **common, **options
        )
    else:
        found = sorted(d.name for d in source.glob("*_3d")) if source.is_dir() else []
        if found:  # a dataset root, but not of --dataset
            raise ValueError(f"input: {source} has {found}; pass --dataset <prefix> of one")
        if not args.output:
            raise ValueError("--output is required for a scan file or folder of scans")
        if source.is_file():  # one scan; --frames is its own frame folder
            from ggsd.prepare import prepare_scene

            scene_options = {k: v for k, v in common.items() if k not in ("shard", "workers")}
            scene_options.pop("progress")
            result = prepare_scene(
                source,
                args.output,
                dataset=args.dataset or "custom",
                split=args.split,
                **scene_options,
                **options,
            )
            counts = (
                f"{result.num_points:,} points, {result.num_superpoints:,} superpoints, "
                f"{result.num_feature_files} feature files"
            )
            print(
                f"{result.split}/{result.name}: {result.status}, {counts} [{result.seconds:.1f} s]"
            )
            return 0
        summary = prepare_scans(
            source,
            args.output,
            dataset=args.dataset or "custom",
            split=args.split,
            **common,
            **options,
        )
    print(summary.table())
    return 1 if summary.failed else 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``ggsd`` command."""
    parser = argparse.ArgumentParser(
        prog="ggsd",
        description="Open-vocabulary 3D segmentation by Geometry Guided Self-Distillation.",
    )
    parser.add_argument("--version", action="version", version=f"ggsd {ggsd.__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    _demo_parser(sub)
    _train_parser(sub)
    _eval_parser(sub)
    _predict_parser(sub)
    _query_parser(sub)
    _prepare_parser(sub)
    _synthetic_parser(sub)
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of ``ggsd`` and ``python -m ggsd``; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not hasattr(args, "run"):
        parser.print_help()
        return 2
    # This process is ggsd's own: keep freed tensor memory for the next step (GGSD_MALLOC=system
    # opts out; see ggsd.allocator).
    retain_freed_memory()
    try:
        return int(args.run(args))
    except (ValueError, RuntimeError, OSError) as err:
        print(f"ggsd {args.command}: error: {err}", file=sys.stderr)
        return 1
