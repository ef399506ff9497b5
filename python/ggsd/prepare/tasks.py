"""The per-scene work of ``ggsd prepare``: which scenes, and superpoints + fusion for one scene.

:func:`dataset_tasks` / :func:`scan_tasks` list the scenes; :func:`prepare_task` computes one
scene's missing outputs (a failure becomes a ``"failed"`` :class:`SceneResult`, so the other
scenes go on); :func:`existing_outputs` tells whether a scene is already complete.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Optional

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
from ggsd.io import atomic_write_text
from ggsd.prepare.options import FusionOptions, SuperpointOptions, check_shard

#: File types :func:`ggsd.prepare.prepare_scene` accepts as a user's scan (``read_point_cloud``).
SCAN_SUFFIXES = (".ply", ".pth", ".pcd", ".xyz", ".obj", ".off", ".glb", ".gltf", ".stl")


@dataclass(frozen=True)
class SceneTask:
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


# --- which scenes ----------------------------------------------------------------------------


def dataset_tasks(
    root: PathLike, dataset: str, splits: Any, frames: Optional[PathLike] = None
) -> list[SceneTask]:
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
            tasks.append(SceneTask(name, split, path, False, frame_dir))
    if not tasks:
        raise DataError(f"{base / f'{dataset}_3d'}: no .pth scenes in splits {names}")
    return sorted(tasks, key=lambda t: (t.name, t.split))


def scan_tasks(
    source: PathLike, *, split: str = "train", frames: Optional[PathLike] = None
) -> list[SceneTask]:
    """Tasks for a user's scan file, or for every scan file in a folder (sorted by name).

    A single file's frames are ``frames`` itself; a folder's are ``<frames>/<stem>``.
    """
    p = Path(source)
    if p.is_file():
        name = scene_name_from_path(p) if p.suffix == ".pth" else p.stem
        return [SceneTask(name, split, p, True, None if frames is None else Path(frames))]
    if not p.is_dir():
        raise DataError(f"input: {p}: no such file or folder")
    files = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in SCAN_SUFFIXES)
    files = [f for f in files if not f.name.endswith(".labels.ply")]
    if not files:
        raise DataError(f"input: {p}: no scan files ({', '.join(SCAN_SUFFIXES)})")
    tasks = []
    for f in files:
        name = f.stem[: -len(SCANNET_SUFFIX)] if f.stem.endswith(SCANNET_SUFFIX) else f.stem
        frame_dir = None if frames is None else Path(frames) / name
        tasks.append(SceneTask(name, split, f, True, frame_dir))
    names = [t.name for t in tasks]
    if len(set(names)) != len(names):
        raise DataError(f"input: {p}: two scans share a name: {sorted(names)}")
    return tasks


def shard_tasks(items: list[Any], shard: tuple[int, int]) -> list[Any]:
    """Items ``index, index + count, …`` of ``items`` (already sorted): a disjoint cover."""
    index, count = check_shard(shard)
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
            **dataclasses.asdict(options.vccs()),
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


def _resolve_extractor(fusion: FusionOptions, task: SceneTask) -> Any:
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


def features_done(feature_dir: Path, name: str) -> int:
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


#: Suffix of the file recording how a scene's features were fused (beside its ``.pt`` files).
FUSION_RECORD_SUFFIX = ".fusion.json"


def fusion_record_path(feature_dir: Path, name: str) -> Path:
    """``<feature_dir>/<scene>.fusion.json``: the settings the scene's features were fused with."""
    return Path(feature_dir) / f"{name}{FUSION_RECORD_SUFFIX}"


def read_fusion_record(feature_dir: Path, name: str) -> Optional[dict[str, Any]]:
    """The recorded fusion settings of a scene (:meth:`FusionOptions.settings`), or None."""
    path = fusion_record_path(feature_dir, name)
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as err:
        raise DataError(f"{path}: unreadable fusion record ({err})") from None
    if not isinstance(record, dict):
        raise DataError(f"{path}: a fusion record must be a JSON object")
    return record


def _differences(recorded: dict[str, Any], wanted: dict[str, Any]) -> list[str]:
    missing = "<not recorded>"
    return [
        f"{k}={recorded.get(k, missing)!r} (asked: {v!r})"
        for k, v in wanted.items()
        if recorded.get(k, missing) != v
    ]


def _superpoint_params(options: SuperpointOptions) -> dict[str, Any]:
    """The keys :func:`_superpoints` records that the options decide (see its ``params``)."""
    if options.method == "vccs":
        return {"method": "vccs", **dataclasses.asdict(options.vccs())}
    return {
        "method": "outdoor",
        "plane_threshold": options.plane_threshold,
        "cluster_radius": options.cluster_radius,
        "iterations": options.ransac_iterations,
        "seed": options.ransac_seed,
    }


def settings_conflicts(
    task: SceneTask,
    output: Path,
    dataset: str,
    superpoints: SuperpointOptions,
    fusion: Optional[FusionOptions],
) -> list[str]:
    """Outputs of the scene a resumed run would keep although other settings made them.

    A readable superpoint file whose recorded parameters differ from ``superpoints``; complete
    fused features whose ``<scene>.fusion.json`` differs from ``fusion.settings()`` or is
    missing (features fused before ggsd recorded settings, or by another tool). Each entry
    names the file and the differing settings.
    """
    conflicts = []
    if superpoints.method != "none":
        path = superpoints_path(output, dataset, task.name)
        try:
            recorded = read_superpoints(path).params
        except DataError:  # missing or unreadable: recomputed anyway
            recorded = None
        if recorded is not None:
            diff = _differences(recorded, _superpoint_params(superpoints))
            if diff:
                conflicts.append(f"{path}: {', '.join(diff)}")
    if fusion is not None:
        feature_dir = features_path(output, dataset, fusion.teacher, task.name).parent
        if features_done(feature_dir, task.name):
            recorded = read_fusion_record(feature_dir, task.name)
            path = fusion_record_path(feature_dir, task.name)
            if recorded is None:
                conflicts.append(f"{path}: missing (fused features of unknown settings)")
            else:
                diff = _differences(recorded, fusion.settings())
                if diff:
                    conflicts.append(f"{path}: {', '.join(diff)}")
    return conflicts


def _without_depth(frames: Iterator[Any]) -> Iterator[Any]:
    """The frames with ``depth=None`` and intrinsics rescaled to the colour image.

    Without depth there is no occlusion test: :func:`ggsd.fusion.fuse_scene` keeps every point
    with camera z > 0 that projects inside the image minus the border.
    """
    from ggsd.geom import scale_intrinsics

    for frame in frames:
        if frame.color is None:
            raise DataError(f"frame {frame.name}: fusion without depth needs the colour image")
        depth_size = tuple(frame.depth.shape[:2])
        color_size = tuple(frame.color.shape[:2])
        intrinsics = scale_intrinsics(frame.intrinsics, depth_size, color_size)
        yield dataclasses.replace(frame, depth=None, intrinsics=intrinsics)


def _fuse(
    task: SceneTask, scene: Scene, fusion: FusionOptions, root: Path, dataset: str
) -> tuple[int, int]:
    from ggsd.data.scannet import iter_frames
    from ggsd.fusion import fuse_scene

    if task.frames is None or not task.frames.is_dir():
        raise DataError(f"scene {task.name}: no frame folder {task.frames}")
    preset = fusion.preset
    extractor = _resolve_extractor(fusion, task)
    frames = iter_frames(task.frames, every=preset.frame_step, depth_scale=preset.depth_scale)
    if not preset.use_depth:
        frames = _without_depth(frames)
    fused = fuse_scene(
        scene.points,
        frames,
        extractor,
        frame_step=1,  # iter_frames already takes every k-th frame
        relative_depth_tolerance=preset.relative_depth_tolerance,
        border=preset.border,
    )
    if fusion.chunk_points is not None and task.split in fusion.chunk_splits:
        masks = _chunk_masks(fused.feature_mask, fusion.chunk_points, fusion.seed, task.name)
    else:
        masks = [fused.feature_mask]
    dense_rows = np.full(fused.num_points, -1, np.int64)
    dense_rows[fused.feature_mask] = np.arange(int(fused.feature_mask.sum()))
    feature_dir = features_path(root, dataset, fusion.teacher, task.name).parent
    # Stale chunks of an earlier run with more chunks would be read as this scene's (only the
    # <scene>_<k>.pt files this writes; a <scene>.pt is never deleted).
    for path in fused_feature_paths(feature_dir, task.name):
        if path.name != f"{task.name}.pt":
            path.unlink()
    # The record goes after the old chunks are gone and before the new chunk 0: a complete
    # scene's record always describes its files.
    record = json.dumps(fusion.settings(), indent=2, sort_keys=True) + "\n"
    atomic_write_text(fusion_record_path(feature_dir, task.name), record)
    # Chunk 0 last: its presence marks the scene's feature files complete.
    for k in reversed(range(len(masks))):
        rows = dense_rows[masks[k]]
        write_fused_features(
            features_path(root, dataset, fusion.teacher, task.name, k),
            fused.features[rows],
            masks[k],
        )
    return len(masks), fused.num_views or 0  # always set by fuse_scene


def prepare_task(
    task: SceneTask,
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


def existing_outputs(
    task: SceneTask,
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
        num_files = features_done(feature_dir, task.name)
        if not num_files:
            return None
    return num_points, num_sp, num_files


def _run_task(
    task: SceneTask,
    output: Path,
    dataset: str,
    superpoints: SuperpointOptions,
    fusion: Optional[FusionOptions],
    overwrite: bool,
    start: float,
) -> SceneResult:
    if not overwrite:
        found = existing_outputs(task, output, dataset, superpoints, fusion)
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
        files = 0 if overwrite else features_done(feature_dir, task.name)
        if not files:
            files, views = _fuse(task, scene, fusion, output, dataset)
    seconds = time.perf_counter() - start
    return SceneResult(
        task.name, task.split, "done", scene.num_points, num_sp, files, views, seconds
    )


__all__ = [
    "FUSION_RECORD_SUFFIX",
    "SCAN_SUFFIXES",
    "SceneResult",
    "SceneTask",
    "dataset_tasks",
    "existing_outputs",
    "features_done",
    "fusion_record_path",
    "prepare_task",
    "read_fusion_record",
    "scan_tasks",
    "settings_conflicts",
    "shard_tasks",
]
