"""The resumable loop of ``ggsd prepare`` and its entry points.

:func:`prepare_dataset`, :func:`prepare_scans` and :func:`prepare_scene` resolve the options
(:mod:`ggsd.prepare.options`), list the scenes and run :func:`ggsd.prepare.tasks.prepare_task`
on each, in worker processes with a progress bar.

Resuming: a scene whose outputs exist and are readable is skipped, so a killed run resumes where
it stopped. Settings are recorded with the outputs (each superpoint file carries its parameters;
each scene's fused features have a ``<scene>.fusion.json`` with the fusion preset values and
chunking). A resumed run whose settings differ from the recorded ones, or that finds fused
features without a record, **refuses** with a :class:`ConfigError` listing the files and the
differing values, before computing anything: silently skipping would mix settings in one
dataset (the bug where ``--dataset matterport`` fused with ScanNet's threshold), and silently
recomputing could throw away days of fusion. ``overwrite=True`` (``--overwrite``) recomputes,
another ``teacher`` name (``--teacher``) or ``output`` keeps both.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import multiprocessing
import os
import pickle
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np

from ggsd._types import PathLike
from ggsd.data.openscene import SCANNET_SUFFIX, scene_3d_path, write_scene_3d
from ggsd.errors import ConfigError, DataError
from ggsd.prepare.options import (
    ExtractorSpec,
    FusionOptions,
    SuperpointOptions,
    check_shard,
    fusion_options,
    parse_shard,
    split_options,
)
from ggsd.prepare.tasks import (
    FUSION_RECORD_SUFFIX,
    SceneResult,
    SceneTask,
    dataset_tasks,
    existing_outputs,
    prepare_task,
    scan_tasks,
    settings_conflicts,
    shard_tasks,
)


@dataclass(frozen=True)
class PrepareSummary:
    """The result of :func:`prepare_dataset`.

    Attributes:
        scenes: one :class:`SceneResult` per scene of this shard, sorted by (name, split).
        seconds: total wall time.
        workers: worker processes used (1 = in-process).
        shard: ``(index, count)``.
    """

    scenes: tuple[SceneResult, ...]
    seconds: float
    workers: int = 1
    shard: tuple[int, int] = (0, 1)

    def count(self, status: str) -> int:
        """Scenes with this status (``"done"``, ``"skipped"``, ``"failed"``)."""
        return sum(r.status == status for r in self.scenes)

    @property
    def failed(self) -> tuple[SceneResult, ...]:
        """The scenes that failed."""
        return tuple(r for r in self.scenes if r.status == "failed")

    def table(self) -> str:
        """A plain-text summary: counts, points and superpoints per scene, time."""
        ok = [r for r in self.scenes if r.status != "failed"]
        points = np.array([r.num_points for r in ok], np.int64)
        sps = np.array([r.num_superpoints for r in ok], np.int64)
        done = [r for r in self.scenes if r.status == "done"]

        def stats(values: np.ndarray) -> str:
            if not values.size:
                return "-"
            return f"{values.mean():,.0f} / {values.min():,} / {values.max():,}"

        rows = [
            ("shard", f"{self.shard[0]}/{self.shard[1]}"),
            ("workers", str(self.workers)),
            ("scenes", str(len(self.scenes))),
            ("  done", str(len(done))),
            ("  skipped", str(self.count("skipped"))),
            ("  failed", str(self.count("failed"))),
            ("points (mean / min / max)", stats(points)),
            ("superpoints (mean / min / max)", stats(sps)),
            ("feature files", str(sum(r.num_feature_files for r in ok))),
            ("seconds (total)", f"{self.seconds:.1f}"),
            (
                "seconds per computed scene",
                f"{np.mean([r.seconds for r in done]):.2f}" if done else "-",
            ),
        ]
        width = max(len(k) for k, _ in rows)
        lines = [f"{k:<{width}}  {v}" for k, v in rows]
        lines += [f"FAILED {r.split}/{r.name}: {r.error}" for r in self.failed]
        return "\n".join(lines)


# --- resuming --------------------------------------------------------------------------------

_TEMP = re.compile(r"^\.(?P<target>.+)\.[^.]+\.tmp$")  # ggsd.io.atomic_open's temporary names


def _scene_of_target(target: str) -> str:
    """The scene of an output file: ``room_vh_clean_2.pth``, ``room.fusion.json`` → room.

    ``room_3.pt`` gives ``room_3``: the caller strips the chunk index.
    """
    if target.endswith(FUSION_RECORD_SUFFIX):
        return target[: -len(FUSION_RECORD_SUFFIX)]
    stem = target.rsplit(".", 1)[0]
    stem = stem[: -len(SCANNET_SUFFIX)] if stem.endswith(SCANNET_SUFFIX) else stem
    return stem


def remove_stale_temporaries(
    tasks: list[SceneTask], output: Path, dataset: str, fusion: Optional[FusionOptions]
) -> int:
    """Deletes temporary files a killed run left for these scenes (not other shards'); count."""
    names = {t.name for t in tasks}
    folders = {output / f"{dataset}_superpoints"}
    folders |= {output / f"{dataset}_3d" / t.split for t in tasks if t.is_scan}
    feature_folder = None
    if fusion is not None:
        feature_folder = output / f"{dataset}_multiview_{fusion.teacher}"
        folders.add(feature_folder)
    removed = 0
    for folder in folders:
        if not folder.is_dir():
            continue
        for entry in folder.iterdir():
            match = _TEMP.match(entry.name)
            if not match:
                continue
            scene = _scene_of_target(match.group("target"))
            if folder == feature_folder and scene not in names:
                scene = re.sub(r"_\d+$", "", scene)  # <scene>_<k>.pt
            if scene in names:
                entry.unlink(missing_ok=True)
                removed += 1
    return removed


def check_settings(
    tasks: list[SceneTask],
    output: Path,
    dataset: str,
    superpoints: SuperpointOptions,
    fusion: Optional[FusionOptions],
) -> None:
    """Refuses to resume over outputs made with other settings (see the module docstring).

    Raises:
        ConfigError: some scenes' outputs were made with other settings (lists them).
        DataError: a fusion record is unreadable.
    """
    conflicts = [
        c for t in tasks for c in settings_conflicts(t, output, dataset, superpoints, fusion)
    ]
    if not conflicts:
        return
    shown = "\n  ".join(conflicts[:5])
    more = f"\n  … and {len(conflicts) - 5} more" if len(conflicts) > 5 else ""
    asked = (
        "" if fusion is None else f" (fusion preset {fusion.preset.name!r}: {fusion.settings()})"
    )
    raise ConfigError(
        f"{len(conflicts)} existing outputs in {output} were made with other settings than "
        f"this run's{asked}:\n  {shown}{more}\n"
        "Pass overwrite=True (--overwrite) to recompute them with this run's settings, or "
        "another output folder or teacher name (--output, --teacher) to keep both."
    )


# --- the loop --------------------------------------------------------------------------------


def _worker_init() -> None:
    # One Rust thread per worker process: the processes already use every core.
    os.environ["GGSD_NUM_THREADS"] = "1"


def run_tasks(
    tasks: list[SceneTask],
    output: Path,
    dataset: str,
    superpoints: SuperpointOptions,
    fusion: Optional[FusionOptions],
    *,
    workers: Optional[int],
    overwrite: bool,
    progress: bool,
    shard: tuple[int, int],
) -> PrepareSummary:
    """Prepares ``tasks`` (skipping finished scenes unless ``overwrite``) in ``workers`` processes.

    Raises:
        ConfigError: bad ``workers``, an unpicklable extractor for ``workers > 1``, or finished
            outputs of other settings (:func:`check_settings`).
    """
    from tqdm.auto import tqdm

    start = time.perf_counter()
    if workers is None:
        workers = min(2, os.cpu_count() or 1)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"workers must be an int >= 1, got {workers!r}")
    args = (output, dataset, superpoints, fusion, overwrite)
    remove_stale_temporaries(tasks, output, dataset, fusion)
    results: list[SceneResult] = []
    if not overwrite:  # finished scenes are recognised here, without starting workers
        check_settings(tasks, output, dataset, superpoints, fusion)
    bar = tqdm(total=len(tasks), disable=not progress, unit="scene", desc="prepare")
    if not overwrite:
        todo = []
        for task in tasks:
            found = existing_outputs(task, *args[:-1])
            if found is None:
                todo.append(task)
            else:
                results.append(SceneResult(task.name, task.split, "skipped", *found))
                bar.update()
        tasks = todo
    workers = max(1, min(workers, len(tasks)))
    if workers > 1 and fusion is not None and not isinstance(fusion.extractor, (str, type(None))):
        try:
            pickle.dumps(fusion.extractor)
        except (pickle.PicklingError, TypeError, AttributeError) as err:
            bar.close()
            raise ConfigError(
                f"extractor must be picklable to run in {workers} worker processes ({err}); "
                "pass workers=1 or the extractor as 'module:factory'"
            ) from None
    try:
        if workers == 1:
            for task in tasks:
                results.append(prepare_task(task, *args))
                bar.update()
        else:
            context = multiprocessing.get_context("spawn")  # fork-unsafe: torch, rayon pools
            with concurrent.futures.ProcessPoolExecutor(
                workers, mp_context=context, initializer=_worker_init
            ) as pool:
                futures = [pool.submit(prepare_task, task, *args) for task in tasks]
                for future in concurrent.futures.as_completed(futures):
                    results.append(future.result())
                    bar.update()
    finally:
        bar.close()
    results.sort(key=lambda r: (r.name, r.split))
    return PrepareSummary(tuple(results), time.perf_counter() - start, workers, shard)


# --- public entry points ---------------------------------------------------------------------


def prepare_dataset(
    root: PathLike,
    dataset: str,
    *,
    splits: Any = ("train", "val"),
    output: Optional[PathLike] = None,
    superpoints: str = "vccs",
    frames: Optional[PathLike] = None,
    extractor: Optional[ExtractorSpec] = None,
    features: Optional[PathLike] = None,
    teacher: Optional[str] = None,
    fusion_preset: Optional[str] = None,
    shard: Any = (0, 1),
    workers: Optional[int] = None,
    overwrite: bool = False,
    progress: bool = True,
    **options: Any,
) -> PrepareSummary:
    """Computes the superpoint (and fused-feature) cache of every scene of a dataset.

    Args:
        root: the OpenScene-layout dataset root (``<root>/<dataset>_3d/<split>/*.pth``).
        dataset: the dataset prefix (``"scannet"``, ``"matterport"``, ``"nuscenes"``…); it
            chooses the fusion preset (:func:`ggsd.prepare.preset_for_dataset`).
        splits: split names (or one).
        output: where the caches go (default: ``root``), in the same layout.
        superpoints: ``"vccs"``, ``"outdoor"`` or ``"none"``.
        frames: folder with one RGB-D frame folder per scene (``<frames>/<scene>/``); with
            ``extractor`` or ``features``, enables fusion.
        extractor: the 2D teacher (:class:`ggsd.fusion.FeatureExtractor`, picklable for
            ``workers > 1``, or ``"module:factory"``).
        features: precomputed per-frame maps ``<features>/<scene>/<frame>.npy|.pt``.
        teacher: feature folder suffix (``<dataset>_multiview_<teacher>``); needed for fusion.
        fusion_preset: a key of :data:`ggsd.prepare.FUSION_PRESETS` (default: the dataset's).
        shard: ``(index, count)`` or ``"I/N"``: this machine's part of the sorted scenes.
        workers: worker processes (default ``min(2, cpu_count)``; 1 runs in this process).
        overwrite: recompute scenes whose outputs exist (also those of other settings).
        progress: show a tqdm bar.
        **options: :class:`SuperpointOptions` fields (``voxel_size``, ``seed_spacing``, …;
            defaults :data:`ggsd.geom.VCCS_DEFAULTS`), overrides of the fusion preset
            (``frame_step``, ``depth_scale``, ``relative_depth_tolerance``, ``border``,
            ``use_depth``; None keeps the preset's) and the chunking (``chunk_points``,
            ``chunk_splits``, ``seed``).

    Returns:
        The summary (per-scene results; failed scenes carry their error, the others go on).

    Raises:
        DataError: missing root/split folders or no scenes.
        ConfigError: bad shard, workers, options, a fusion set-up missing a piece, or finished
            outputs made with other settings (without ``overwrite``; see the module docstring).
    """
    shard_pair = parse_shard(shard) if isinstance(shard, str) else check_shard(shard)
    sp, fusion_kwargs = split_options(options)
    sp = dataclasses.replace(sp, method=superpoints)
    fusion = fusion_options(
        dataset, frames, extractor, features, teacher, fusion_kwargs, fusion_preset
    )
    if superpoints == "none" and fusion is None:
        raise ConfigError("nothing to prepare: superpoints='none' and no frames to fuse")
    tasks = shard_tasks(dataset_tasks(root, dataset, splits, frames), shard_pair)
    out = Path(root) if output is None else Path(output)
    return run_tasks(
        tasks,
        out,
        dataset,
        sp,
        fusion,
        workers=workers,
        overwrite=overwrite,
        progress=progress,
        shard=shard_pair,
    )


def prepare_scans(
    source: PathLike,
    output: PathLike,
    *,
    dataset: str = "custom",
    split: str = "train",
    overwrite: bool = False,
    **kwargs: Any,
) -> PrepareSummary:
    """:func:`prepare_dataset` for a user's scans: one file (PLY, mesh, ``.pth``…) or a folder.

    Each scan is first written as ``<output>/<dataset>_3d/<split>/<name>.pth`` (scans already
    there are kept unless ``overwrite``), so ``output`` becomes an OpenScene-layout dataset
    (``data.root = output``, ``data.dataset = dataset``); then ``prepare_dataset(output, dataset,
    splits=split, **kwargs)`` computes the caches of that split. Frames of scan ``<stem>`` are
    ``<frames>/<stem>/`` (for one scan with its own frame folder, see :func:`prepare_scene`).

    Args:
        source: a scan file or a folder of them (``SCAN_SUFFIXES``).
        output: the dataset root to write.
        dataset: the dataset prefix of ``output``.
        split: the split the scans go to.
        overwrite: re-import the scans and recompute their caches.
        **kwargs: the keyword arguments of :func:`prepare_dataset`.
    """
    from ggsd.data.scannet import read_point_cloud

    for task in scan_tasks(source, split=split):
        target = scene_3d_path(output, dataset, split, task.name)
        if overwrite or not target.is_file():  # written atomically: present means complete
            write_scene_3d(target, read_point_cloud(task.source, task.name))
    return prepare_dataset(output, dataset, splits=split, overwrite=overwrite, **kwargs)


def prepare_scene(
    source: PathLike,
    output: PathLike,
    *,
    dataset: str = "custom",
    split: str = "train",
    name: Optional[str] = None,
    superpoints: str = "vccs",
    frames: Optional[PathLike] = None,
    extractor: Optional[ExtractorSpec] = None,
    features: Optional[PathLike] = None,
    teacher: Optional[str] = None,
    fusion_preset: Optional[str] = None,
    overwrite: bool = False,
    **options: Any,
) -> SceneResult:
    """Prepares one user scan (PLY / mesh / point cloud, optional RGB-D frame folder), in-process.

    Writes ``<output>/<dataset>_3d/<split>/<name>.pth``, its superpoints and (given ``frames``
    and ``extractor`` or ``features``, here the scene's own maps folder ``<features>/<frame>``)
    its fused features. Arguments as :func:`prepare_scans`.

    Raises:
        DataError / ConfigError: bad inputs, or the scene failed (the message says why).
    """
    tasks = scan_tasks(source, split=split, frames=frames)
    if len(tasks) != 1:
        raise DataError(f"input: {source}: expected one scan file")
    task = tasks[0] if name is None else dataclasses.replace(tasks[0], name=name)
    sp, fusion_kwargs = split_options(options)
    sp = dataclasses.replace(sp, method=superpoints)
    if features is not None:
        from ggsd.fusion import PrecomputedFeatures

        if extractor is not None:
            raise ConfigError("fusion needs exactly one of extractor and features, got both")
        if not Path(features).is_dir():
            raise DataError(f"features: {features}: no such folder")
        extractor = PrecomputedFeatures(features)
    fusion = fusion_options(dataset, frames, extractor, None, teacher, fusion_kwargs, fusion_preset)
    out = Path(output)
    remove_stale_temporaries([task], out, dataset, fusion)
    if not overwrite:
        check_settings([task], out, dataset, sp, fusion)
    result = prepare_task(task, out, dataset, sp, fusion, overwrite)
    if result.status == "failed":
        raise DataError(f"scene {result.name}: {result.error}")
    return result


__all__ = [
    "PrepareSummary",
    "check_settings",
    "prepare_dataset",
    "prepare_scans",
    "prepare_scene",
    "remove_stale_temporaries",
    "run_tasks",
]
