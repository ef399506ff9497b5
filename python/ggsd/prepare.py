"""``ggsd prepare``: the per-scene caches training reads (superpoints, fused 2D features).

For every scene of an OpenScene-layout dataset (or a user's own scans), computes

* superpoints: VCCS (:func:`ggsd.geom.supervoxels`, indoors) or the supplement's outdoor recipe
  (:func:`ggsd.geom.outdoor_superpoints`, LiDAR), written with
  :func:`ggsd.data.openscene.write_superpoints` to ``<output>/<dataset>_superpoints/<scene>.pt``
  together with the parameters;
* given RGB-D frames and a 2D teacher, fused features (:func:`ggsd.fusion.fuse_scene`) written
  with :func:`ggsd.data.openscene.write_fused_features` to
  ``<output>/<dataset>_multiview_<teacher>/<scene>_<k>.pt``.

Every file is written atomically; a scene whose outputs exist and are readable is skipped, so a
killed run resumes where it stopped. Scenes run in parallel worker processes (spawned, each with
``GGSD_NUM_THREADS=1`` so the Rust pools do not oversubscribe the cores), and ``shard=(i, n)``
lets ``n`` machines split a dataset: of the scenes sorted by (name, split), shard ``i`` takes
every ``n``-th one starting at ``i``.

Frames of scene ``<scene>`` are read from ``<frames>/<scene>/`` (ScanNet's / OpenScene's 2D
layout: ``color/``, ``depth/``, ``pose/``, optional ``intrinsic/intrinsic_depth.txt``; see
:func:`ggsd.data.scannet.iter_frames`).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import importlib
import multiprocessing
import os
import pickle
import re
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Union

import numpy as np

from ggsd._types import PathLike
from ggsd.data.openscene import (
    SCANNET_SUFFIX,
    features_path,
    fused_feature_paths,
    read_fused_features,
    read_scene_3d,
    read_superpoints,
    scene_3d_path,
    scene_name_from_path,
    superpoints_path,
    write_fused_features,
    write_scene_3d,
    write_superpoints,
)
from ggsd.data.scene import Scene
from ggsd.errors import ConfigError, DataError

#: File types :func:`prepare_scene` accepts as a user's scan (read by ``read_point_cloud``).
SCAN_SUFFIXES = (".ply", ".pth", ".pcd", ".xyz", ".obj", ".off", ".glb", ".gltf", ".stl")

#: Extractor given as ``"module:factory"`` (a zero-argument callable returning the extractor),
#: resolved inside each worker so that nothing unpicklable crosses processes.
ExtractorSpec = Union[str, Any]


@dataclass(frozen=True)
class SuperpointOptions:
    """How superpoints are computed (recorded in each superpoint file).

    Attributes:
        method: ``"vccs"`` (indoor scans, paper §3.2), ``"outdoor"`` (RANSAC ground plane +
            Euclidean clusters, supplement) or ``"none"``.
        voxel_size: VCCS voxel edge, metres (paper: 0.02).
        seed_spacing: VCCS seed spacing, metres (paper: 0.5).
        search_radius: VCCS search radius, metres (paper: 0.5).
        w_color: VCCS colour weight (paper: 0.2).
        w_spatial: VCCS spatial weight (paper: 0.4).
        w_normal: VCCS normal weight (paper: 1.0).
        normal_radius: VCCS normal-estimation radius, metres (None: PCA over each voxel's
            2-ring of 26-neighbours, as PCL; see :func:`ggsd.geom.supervoxels`).
        adjacency_radius: VCCS centroid-link adjacency, metres (None: 26-neighbours).
        plane_threshold: outdoor RANSAC inlier distance, metres (supplement: 0.2).
        cluster_radius: outdoor Euclidean linking distance, metres (supplement: 0.2).
        ransac_iterations: outdoor RANSAC hypotheses.
        ransac_seed: outdoor RANSAC seed.
    """

    method: str = "vccs"
    voxel_size: float = 0.02
    seed_spacing: float = 0.5
    search_radius: float = 0.5
    w_color: float = 0.2
    w_spatial: float = 0.4
    w_normal: float = 1.0
    normal_radius: Optional[float] = None
    adjacency_radius: Optional[float] = None
    plane_threshold: float = 0.2
    cluster_radius: float = 0.2
    ransac_iterations: int = 1000
    ransac_seed: int = 0

    def __post_init__(self) -> None:
        if self.method not in ("vccs", "outdoor", "none"):
            raise ConfigError(
                f"superpoints must be 'vccs', 'outdoor' or 'none', got {self.method!r}"
            )


@dataclass(frozen=True)
class FusionOptions:
    """Where frames and teacher features come from and how they are fused.

    Attributes:
        frames: folder holding one ScanNet-style frame folder per scene (``<frames>/<scene>``),
            or, for :func:`prepare_scene`, the scene's own frame folder.
        teacher: name of the feature folder ``<dataset>_multiview_<teacher>``.
        extractor: a :class:`ggsd.fusion.FeatureExtractor` (picklable when ``workers > 1``) or
            ``"module:factory"``; exclusive with ``features``.
        features: folder of precomputed maps ``<features>/<scene>/<frame>.npy|.pt``
            (:class:`ggsd.fusion.PrecomputedFeatures`).
        frame_step: every k-th frame (ScanNet: 20).
        depth_scale: raw depth units per metre (ScanNet 1000, Matterport 4000).
        relative_depth_tolerance: occlusion tolerance, fraction of the depth (ScanNet 0.25).
        border: pixels cut at each image edge (OpenScene: 10).
        chunk_points: split the fused features of ``chunk_splits`` into a seeded random
            partition ``<scene>_<k>.pt`` of ``ceil(M / chunk_points)`` equal shares of the M
            seen points (at most ``chunk_points`` each; None: one file ``<scene>_0.pt``).
        chunk_splits: the splits that are chunked (training splits).
        seed: seed of the chunking (mixed with the scene name).
    """

    frames: Path
    teacher: str
    extractor: Optional[ExtractorSpec] = None
    features: Optional[Path] = None
    frame_step: int = 20
    depth_scale: float = 1000.0
    relative_depth_tolerance: float = 0.25
    border: int = 10
    chunk_points: Optional[int] = None
    chunk_splits: tuple[str, ...] = ("train",)
    seed: int = 0


@dataclass(frozen=True)
class _Task:
    """One scene to prepare; ``source`` is an OpenScene ``.pth`` or a user's scan."""

    name: str
    split: str
    source: Path
    is_scan: bool  # a user's scan: also written as an OpenScene 3D file
    frames: Optional[Path]


@dataclass(frozen=True)
class SceneResult:
    """What happened to one scene.

    Attributes:
        name: scene name.
        split: its split.
        status: ``"done"`` (computed now), ``"skipped"`` (outputs already there) or
            ``"failed"`` (``error`` says why).
        num_points: N.
        num_superpoints: superpoints of the scene (0 without superpoints).
        num_feature_files: fused-feature files written or found.
        num_views: views fused (0 when skipped or without fusion).
        seconds: wall time spent on it.
        error: the error message of a failed scene.
    """

    name: str
    split: str
    status: str
    num_points: int = 0
    num_superpoints: int = 0
    num_feature_files: int = 0
    num_views: int = 0
    seconds: float = 0.0
    error: str = ""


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


def parse_shard(text: str) -> tuple[int, int]:
    """``"I/N"`` → ``(I, N)`` with ``0 <= I < N``.

    Raises:
        ConfigError: not of the form ``I/N`` or out of range.
    """
    match = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", str(text))
    if not match:
        raise ConfigError(f"shard must be 'I/N' with integers 0 <= I < N, got {text!r}")
    return _check_shard((int(match.group(1)), int(match.group(2))))


def _check_shard(shard: Any) -> tuple[int, int]:
    try:
        index, count = (int(v) for v in shard)
    except (TypeError, ValueError):
        raise ConfigError(f"shard must be (index, count), got {shard!r}") from None
    if count < 1 or not 0 <= index < count:
        raise ConfigError(f"shard must satisfy 0 <= index < count, got {index}/{count}")
    return index, count


def shard_tasks(items: list[Any], shard: tuple[int, int]) -> list[Any]:
    """Items ``index, index + count, …`` of ``items`` (already sorted): a disjoint cover."""
    index, count = _check_shard(shard)
    return items[index::count]


# --- one scene -------------------------------------------------------------------------------


def _superpoints(scene: Scene, options: SuperpointOptions) -> tuple[np.ndarray, dict[str, Any]]:
    from ggsd import geom

    if options.method == "vccs":
        colors = scene.colors if scene.colors is not None else np.zeros_like(scene.points)
        result = geom.supervoxels(
            scene.points,
            colors,
            scene.normals,
            voxel_size=options.voxel_size,
            seed_spacing=options.seed_spacing,
            search_radius=options.search_radius,
            w_color=options.w_color,
            w_spatial=options.w_spatial,
            w_normal=options.w_normal,
            normal_radius=options.normal_radius,
            adjacency_radius=options.adjacency_radius,
            color_range="unit",  # Scene colours are always in [0, 1]
        )
        params = {
            "method": "vccs",
            **result.params,
            "has_colors": scene.colors is not None,
            "has_normals": scene.normals is not None,
        }
        return result.superpoint_ids, params
    ids = geom.outdoor_superpoints(
        scene.points,
        plane_threshold=options.plane_threshold,
        cluster_radius=options.cluster_radius,
        iterations=options.ransac_iterations,
        seed=options.ransac_seed,
    )
    params = {
        "method": "outdoor",
        "plane_threshold": options.plane_threshold,
        "cluster_radius": options.cluster_radius,
        "iterations": options.ransac_iterations,
        "seed": options.ransac_seed,
    }
    return ids, params


def _resolve_extractor(fusion: FusionOptions, task: _Task) -> Any:
    from ggsd.fusion import PrecomputedFeatures

    if fusion.features is not None:
        return PrecomputedFeatures(Path(fusion.features) / task.name)
    spec = fusion.extractor
    if isinstance(spec, str):
        module_name, _, attr = spec.partition(":")
        if not module_name or not attr:
            raise ConfigError(f"extractor must be 'module:factory', got {spec!r}")
        factory = getattr(importlib.import_module(module_name), attr)
        return factory()
    return spec


def _chunk_masks(mask: np.ndarray, chunk_points: int, seed: int, name: str) -> list[np.ndarray]:
    """A seeded random partition of the seen points into chunks of about ``chunk_points``."""
    seen = np.flatnonzero(mask)
    k = max(1, int(np.ceil(seen.size / chunk_points)))
    rng = np.random.default_rng([seed, zlib.crc32(name.encode())])
    owner = rng.permutation(seen.size) % k
    out = []
    for c in range(k):
        m = np.zeros_like(mask)
        m[seen[owner == c]] = True
        out.append(m)
    return out


def _features_done(feature_dir: Path, name: str) -> int:
    """Readable feature files of a complete scene, else 0.

    Complete: chunks ``<scene>_0.pt`` … (chunk 0 is written last) or a single ``<scene>.pt``
    (nuScenes' published layout).
    """
    paths = fused_feature_paths(feature_dir, name)
    if not paths or paths[0].name not in (f"{name}_0.pt", f"{name}.pt"):
        return 0
    try:
        for path in paths:
            read_fused_features(path)
    except DataError:
        return 0
    return len(paths)


def _fuse(
    task: _Task, scene: Scene, fusion: FusionOptions, root: Path, dataset: str
) -> tuple[int, int]:
    from ggsd.data.scannet import iter_frames
    from ggsd.fusion import fuse_scene

    if task.frames is None or not task.frames.is_dir():
        raise DataError(f"scene {task.name}: no frame folder {task.frames}")
    extractor = _resolve_extractor(fusion, task)
    frames = iter_frames(task.frames, every=fusion.frame_step, depth_scale=fusion.depth_scale)
    fused = fuse_scene(
        scene.points,
        frames,
        extractor,
        frame_step=1,  # iter_frames already takes every k-th frame
        relative_depth_tolerance=fusion.relative_depth_tolerance,
        border=fusion.border,
    )
    if fusion.chunk_points is not None and task.split in fusion.chunk_splits:
        masks = _chunk_masks(fused.mask, fusion.chunk_points, fusion.seed, task.name)
    else:
        masks = [fused.mask]
    dense_rows = np.full(fused.num_points, -1, np.int64)
    dense_rows[fused.mask] = np.arange(int(fused.mask.sum()))
    feature_dir = features_path(root, dataset, fusion.teacher, task.name).parent
    # Stale chunks of an earlier run with more chunks would be read as this scene's (only the
    # <scene>_<k>.pt files this writes; a <scene>.pt is never deleted).
    for path in fused_feature_paths(feature_dir, task.name):
        if path.name != f"{task.name}.pt":
            path.unlink()
    # Chunk 0 last: its presence marks the scene's feature files complete.
    for k in reversed(range(len(masks))):
        rows = dense_rows[masks[k]]
        write_fused_features(
            features_path(root, dataset, fusion.teacher, task.name, k),
            fused.features[rows],
            masks[k],
        )
    return len(masks), fused.num_views or 0  # always set by fuse_scene


def _prepare_task(
    task: _Task,
    output: Path,
    dataset: str,
    superpoints: SuperpointOptions,
    fusion: Optional[FusionOptions],
    overwrite: bool,
) -> SceneResult:
    """Prepares one scene; errors become a ``"failed"`` result so the other scenes go on."""
    start = time.perf_counter()
    try:
        return _run_task(task, output, dataset, superpoints, fusion, overwrite, start)
    except (ValueError, RuntimeError, OSError, TypeError) as err:
        return SceneResult(
            task.name,
            task.split,
            "failed",
            seconds=time.perf_counter() - start,
            error=f"{type(err).__name__}: {err}",
        )


def _existing(
    task: _Task,
    output: Path,
    dataset: str,
    superpoints: SuperpointOptions,
    fusion: Optional[FusionOptions],
) -> Optional[tuple[int, int, int]]:
    """(points, superpoints, feature files) when every output of the scene is readable."""
    num_points = num_sp = num_files = 0
    if task.is_scan:
        path = scene_3d_path(output, dataset, task.split, task.name)
        try:
            num_points = read_scene_3d(path).num_points
        except DataError:
            return None
    if superpoints.method != "none":
        try:
            ids = read_superpoints(superpoints_path(output, dataset, task.name)).superpoint_ids
        except DataError:
            return None
        num_points, num_sp = ids.shape[0], int(ids.max()) + 1 if ids.size else 0
    if fusion is not None:
        feature_dir = features_path(output, dataset, fusion.teacher, task.name).parent
        num_files = _features_done(feature_dir, task.name)
        if not num_files:
            return None
    return num_points, num_sp, num_files


def _run_task(
    task: _Task,
    output: Path,
    dataset: str,
    superpoints: SuperpointOptions,
    fusion: Optional[FusionOptions],
    overwrite: bool,
    start: float,
) -> SceneResult:
    if not overwrite:
        found = _existing(task, output, dataset, superpoints, fusion)
        if found is not None:
            n, k, files = found
            return SceneResult(task.name, task.split, "skipped", n, k, files)
    if task.is_scan:
        from ggsd.data.scannet import read_point_cloud

        scene = read_point_cloud(task.source, task.name)
        write_scene_3d(scene_3d_path(output, dataset, task.split, task.name), scene)
    else:
        scene = read_scene_3d(task.source, task.name)
    num_sp = 0
    if superpoints.method != "none":
        sp_path = superpoints_path(output, dataset, task.name)
        done = None
        if not overwrite:
            try:
                done = read_superpoints(sp_path, scene.num_points).superpoint_ids
            except DataError:
                done = None
        if done is None:
            ids, params = _superpoints(scene, superpoints)
            write_superpoints(sp_path, ids, params)
            done = ids
        num_sp = int(done.max()) + 1 if done.size else 0
    files = views = 0
    if fusion is not None:
        feature_dir = features_path(output, dataset, fusion.teacher, task.name).parent
        files = 0 if overwrite else _features_done(feature_dir, task.name)
        if not files:
            files, views = _fuse(task, scene, fusion, output, dataset)
    seconds = time.perf_counter() - start
    return SceneResult(
        task.name, task.split, "done", scene.num_points, num_sp, files, views, seconds
    )


_TEMP = re.compile(r"^\.(?P<target>.+)\.[^.]+\.tmp$")  # ggsd.io.atomic_open's temporary names


def _scene_of_target(target: str) -> str:
    """The scene name of an output file name: ``room_vh_clean_2.pth``, ``room_3.pt`` → room."""
    stem = target.rsplit(".", 1)[0]
    stem = stem[: -len(SCANNET_SUFFIX)] if stem.endswith(SCANNET_SUFFIX) else stem
    return stem


def remove_stale_temporaries(
    tasks: list[_Task], output: Path, dataset: str, fusion: Optional[FusionOptions]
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


def _worker_init() -> None:
    # One Rust thread per worker process: the processes already use every core.
    os.environ["GGSD_NUM_THREADS"] = "1"


def _run(
    tasks: list[_Task],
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
    from tqdm.auto import tqdm

    start = time.perf_counter()
    if workers is None:
        workers = min(2, os.cpu_count() or 1)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ConfigError(f"workers must be an int >= 1, got {workers!r}")
    args = (output, dataset, superpoints, fusion, overwrite)
    remove_stale_temporaries(tasks, output, dataset, fusion)
    results: list[SceneResult] = []
    bar = tqdm(total=len(tasks), disable=not progress, unit="scene", desc="prepare")
    if not overwrite:  # finished scenes are recognised here, without starting workers
        todo = []
        for task in tasks:
            found = _existing(task, *args[:-1])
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
            raise ConfigError(
                f"extractor must be picklable to run in {workers} worker processes ({err}); "
                "pass workers=1 or the extractor as 'module:factory'"
            ) from None
    try:
        if workers == 1:
            for task in tasks:
                results.append(_prepare_task(task, *args))
                bar.update()
        else:
            context = multiprocessing.get_context("spawn")  # fork-unsafe: torch, rayon pools
            with concurrent.futures.ProcessPoolExecutor(
                workers, mp_context=context, initializer=_worker_init
            ) as pool:
                futures = [pool.submit(_prepare_task, task, *args) for task in tasks]
                for future in concurrent.futures.as_completed(futures):
                    results.append(future.result())
                    bar.update()
    finally:
        bar.close()
    results.sort(key=lambda r: (r.name, r.split))
    return PrepareSummary(tuple(results), time.perf_counter() - start, workers, shard)


def _fusion_options(
    frames: Optional[PathLike],
    extractor: Optional[ExtractorSpec],
    features: Optional[PathLike],
    teacher: Optional[str],
    fusion_kwargs: dict[str, Any],
) -> Optional[FusionOptions]:
    if frames is None:
        if extractor is not None or features is not None:
            raise ConfigError("an extractor or features folder needs frames (the RGB-D frames)")
        return None
    if (extractor is None) == (features is None):
        raise ConfigError("fusion needs exactly one of extractor and features (given frames)")
    if isinstance(extractor, str) and not re.fullmatch(r"[\w.]+:[\w.]+", extractor):
        raise ConfigError(f"extractor must be 'module:factory', got {extractor!r}")
    if not teacher:
        raise ConfigError("fusion needs a teacher name (the <dataset>_multiview_<teacher> folder)")
    if not Path(frames).is_dir():
        raise DataError(f"frames: {frames}: no such folder")
    if features is not None and not Path(features).is_dir():
        raise DataError(f"features: {features}: no such folder")
    chunk = fusion_kwargs.get("chunk_points")
    if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1):
        raise ConfigError(f"chunk_points must be an int >= 1, got {chunk!r}")
    return FusionOptions(
        frames=Path(frames),
        teacher=teacher,
        extractor=extractor,
        features=None if features is None else Path(features),
        **fusion_kwargs,
    )


_FUSION_KEYS = {f.name for f in dataclasses.fields(FusionOptions)} - {
    "frames",
    "teacher",
    "extractor",
    "features",
}


def _split_options(options: dict[str, Any]) -> tuple[SuperpointOptions, dict[str, Any]]:
    sp_keys = {f.name for f in dataclasses.fields(SuperpointOptions)} - {"method"}
    unknown = set(options) - sp_keys - _FUSION_KEYS
    if unknown:
        valid = ", ".join(sorted(sp_keys | _FUSION_KEYS))
        raise ConfigError(f"unknown options {sorted(unknown)}; valid: {valid}")
    sp = {k: v for k, v in options.items() if k in sp_keys}
    fu = {k: v for k, v in options.items() if k in _FUSION_KEYS}
    return SuperpointOptions(**sp), fu


# --- public entry points ---------------------------------------------------------------------


def dataset_tasks(
    root: PathLike, dataset: str, splits: Any, frames: Optional[PathLike] = None
) -> list[_Task]:
    """Every scene of ``<root>/<dataset>_3d/<split>/*.pth``, sorted by (name, split)."""
    base = Path(root)
    if not base.is_dir():
        raise DataError(f"root: {base}: no such folder")
    names = [splits] if isinstance(splits, str) else list(splits)
    if not names:
        raise ConfigError("splits must name at least one split")
    tasks = []
    for split in names:
        folder = base / f"{dataset}_3d" / split
        if not folder.is_dir():
            raise DataError(f"{folder}: no such folder (expected <root>/{dataset}_3d/{split})")
        for path in sorted(folder.glob("*.pth")):
            name = scene_name_from_path(path)
            frame_dir = None if frames is None else Path(frames) / name
            tasks.append(_Task(name, split, path, False, frame_dir))
    if not tasks:
        raise DataError(f"{base / f'{dataset}_3d'}: no .pth scenes in splits {names}")
    return sorted(tasks, key=lambda t: (t.name, t.split))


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
    shard: Any = (0, 1),
    workers: Optional[int] = None,
    overwrite: bool = False,
    progress: bool = True,
    **options: Any,
) -> PrepareSummary:
    """Computes the superpoint (and fused-feature) cache of every scene of a dataset.

    Args:
        root: the OpenScene-layout dataset root (``<root>/<dataset>_3d/<split>/*.pth``).
        dataset: the dataset prefix (``"scannet"``, ``"matterport"``, ``"nuscenes"``…).
        splits: split names (or one).
        output: where the caches go (default: ``root``), in the same layout.
        superpoints: ``"vccs"``, ``"outdoor"`` or ``"none"``.
        frames: folder with one RGB-D frame folder per scene (``<frames>/<scene>/``); with
            ``extractor`` or ``features``, enables fusion.
        extractor: the 2D teacher (:class:`ggsd.fusion.FeatureExtractor`, picklable for
            ``workers > 1``, or ``"module:factory"``).
        features: precomputed per-frame maps ``<features>/<scene>/<frame>.npy|.pt``.
        teacher: feature folder suffix (``<dataset>_multiview_<teacher>``); needed for fusion.
        shard: ``(index, count)`` or ``"I/N"``: this machine's part of the sorted scenes.
        workers: worker processes (default ``min(2, cpu_count)``; 1 runs in this process).
        overwrite: recompute scenes whose outputs exist.
        progress: show a tqdm bar.
        **options: :class:`SuperpointOptions` fields (``voxel_size=0.02``,
            ``seed_spacing=0.5``, …) and :class:`FusionOptions` fields (``frame_step=20``,
            ``depth_scale``, ``relative_depth_tolerance``, ``border``, ``chunk_points``,
            ``chunk_splits``, ``seed``).

    Returns:
        The summary (per-scene results; failed scenes carry their error, the others go on).

    Raises:
        DataError: missing root/split folders or no scenes.
        ConfigError: bad shard, workers, options or a fusion set-up missing a piece.
    """
    shard_pair = parse_shard(shard) if isinstance(shard, str) else _check_shard(shard)
    sp, fusion_kwargs = _split_options(options)
    sp = dataclasses.replace(sp, method=superpoints)
    fusion = _fusion_options(frames, extractor, features, teacher, fusion_kwargs)
    if superpoints == "none" and fusion is None:
        raise ConfigError("nothing to prepare: superpoints='none' and no frames to fuse")
    tasks = shard_tasks(dataset_tasks(root, dataset, splits, frames), shard_pair)
    out = Path(root) if output is None else Path(output)
    return _run(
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


def scan_tasks(
    source: PathLike, *, split: str = "train", frames: Optional[PathLike] = None
) -> list[_Task]:
    """Tasks for a user's scan file, or for every scan file in a folder (sorted by name).

    A single file's frames are ``frames`` itself; a folder's are ``<frames>/<stem>``.
    """
    p = Path(source)
    if p.is_file():
        name = scene_name_from_path(p) if p.suffix == ".pth" else p.stem
        return [_Task(name, split, p, True, None if frames is None else Path(frames))]
    if not p.is_dir():
        raise DataError(f"input: {p}: no such file or folder")
    files = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in SCAN_SUFFIXES)
    files = [f for f in files if not f.name.endswith(".labels.ply")]
    if not files:
        raise DataError(f"input: {p}: no scan files ({', '.join(SCAN_SUFFIXES)})")
    tasks = []
    for f in files:
        name = f.stem[: -len(SCANNET_SUFFIX)] if f.stem.endswith(SCANNET_SUFFIX) else f.stem
        tasks.append(_Task(name, split, f, True, None if frames is None else Path(frames) / name))
    names = [t.name for t in tasks]
    if len(set(names)) != len(names):
        raise DataError(f"input: {p}: two scans share a name: {sorted(names)}")
    return tasks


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
    sp, fusion_kwargs = _split_options(options)
    sp = dataclasses.replace(sp, method=superpoints)
    if features is not None:
        from ggsd.fusion import PrecomputedFeatures

        if extractor is not None:
            raise ConfigError("fusion needs exactly one of extractor and features, got both")
        if not Path(features).is_dir():
            raise DataError(f"features: {features}: no such folder")
        extractor = PrecomputedFeatures(features)
    fusion = _fusion_options(frames, extractor, None, teacher, fusion_kwargs)
    remove_stale_temporaries([task], Path(output), dataset, fusion)
    result = _prepare_task(task, Path(output), dataset, sp, fusion, overwrite)
    if result.status == "failed":
        raise DataError(f"scene {result.name}: {result.error}")
    return result


__all__ = [
    "FusionOptions",
    "PrepareSummary",
    "SceneResult",
    "SuperpointOptions",
    "dataset_tasks",
    "parse_shard",
    "prepare_dataset",
    "prepare_scans",
    "prepare_scene",
    "remove_stale_temporaries",
    "scan_tasks",
    "shard_tasks",
]
