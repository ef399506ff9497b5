"""Readers and writers of the OpenScene layout (3D scenes ``.pth``, fused 2D features ``.pt``).

Layout under a dataset root (``<dataset>`` is ``scannet``, ``matterport``, ``nuscenes``, …)::

    <root>/<dataset>_3d/<split>/<scene>[_vh_clean_2].pth   (coords, colors, labels) tuple
    <root>/<dataset>_multiview_<teacher>/<scene>_<k>.pt    {"feat", "mask_full"} per view chunk
    <root>/<dataset>_multiview_<teacher>/<scene>.pt        one file per scene (nuScenes)
    <root>/<dataset>_superpoints/<scene>.pt                {"superpoint_ids", "params"} (ggsd)

Every file is read through :func:`safe_load` (``torch.load(weights_only=True)`` with only the
NumPy globals these files need), so a file carrying code is rejected, and written atomically.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np

from ggsd._types import PathLike
from ggsd.data.labels import IGNORE_INDEX
from ggsd.data.scene import Scene
from ggsd.errors import DataError
from ggsd.fusion import FusedFeatures, write_fused_features  # the writer re-exported here
from ggsd.io import load_verified, safe_load, torch_save  # the loaders re-exported here

#: ScanNet's OpenScene 3D files carry this suffix after the scene name.
SCANNET_SUFFIX = "_vh_clean_2"


def _check_finite(path: Path, key: str, array: np.ndarray) -> None:
    """Raises :class:`DataError` naming the file and the first row with a NaN or inf."""
    finite = np.isfinite(array)
    if not finite.all():
        rows = finite.reshape(array.shape[0], -1).all(axis=1) if array.ndim else finite
        row = int(np.flatnonzero(~rows)[0]) if array.ndim else 0
        value = array.reshape(array.shape[0], -1)[row] if array.ndim else array
        bad = value[~np.isfinite(value)][0]
        raise DataError(
            f"{path}: {key} must be finite (no NaN/inf); row {row} holds {bad} "
            f"({int((~rows).sum())} bad row(s) of {array.shape[0]})"
        )


def _as_numpy(value: Any, path: Path, key: str) -> np.ndarray:
    if hasattr(value, "detach"):
        return value.detach().cpu().numpy()
    if isinstance(value, np.ndarray):
        return value
    raise DataError(f"{path}: {key} must be an array or tensor, got {type(value).__name__}")


# --- layout paths ----------------------------------------------------------------------------


def scene_3d_path(root: PathLike, dataset: str, split: str, scene_name: str) -> Path:
    """``<root>/<dataset>_3d/<split>/<scene>.pth`` (ScanNet: ``<scene>_vh_clean_2.pth``)."""
    suffix = SCANNET_SUFFIX if dataset == "scannet" else ""
    return Path(root) / f"{dataset}_3d" / split / f"{scene_name}{suffix}.pth"


def features_path(
    root: PathLike, dataset: str, teacher: str, scene_name: str, chunk: Optional[int] = 0
) -> Path:
    """``<root>/<dataset>_multiview_<teacher>/<scene>_<chunk>.pt`` (``<scene>.pt`` for None)."""
    name = f"{scene_name}.pt" if chunk is None else f"{scene_name}_{int(chunk)}.pt"
    return Path(root) / f"{dataset}_multiview_{teacher}" / name


def superpoints_path(root: PathLike, dataset: str, scene_name: str) -> Path:
    """``<root>/<dataset>_superpoints/<scene>.pt``."""
    return Path(root) / f"{dataset}_superpoints" / f"{scene_name}.pt"


# --- 3D scenes -------------------------------------------------------------------------------


def scene_name_from_path(path: PathLike) -> str:
    """``scene0000_00`` from ``…/scene0000_00_vh_clean_2.pth``; the stem for other datasets."""
    stem = Path(path).name
    stem = stem[: -len(".pth")] if stem.endswith(".pth") else Path(stem).stem
    return stem[: -len(SCANNET_SUFFIX)] if stem.endswith(SCANNET_SUFFIX) else stem


def read_scene_3d(path: PathLike, name: Optional[str] = None) -> Scene:
    """Reads an OpenScene 3D scene ``.pth``: ``(coords, colors, labels)``.

    ``coords`` (N, 3) metres; ``colors`` (N, 3) in [-1, 1] (``rgb / 127.5 - 1``), or the scalar 0
    when the scene has none (nuScenes); ``labels`` (N,) class indices with 255 = ignore (−100 is
    also read as ignore, as OpenScene's loader does; other negatives or values > 255 are errors).

    Returns:
        A :class:`Scene` with colours mapped to [0, 1] (clipped), labels int64, no normals.
    """
    p = Path(path)
    data = safe_load(p)
    if not isinstance(data, (tuple, list)) or len(data) < 3:
        raise DataError(
            f"{p}: expected a (coords, colors, labels) tuple, got {type(data).__name__}"
        )
    coords = _as_numpy(data[0], p, "coords")
    if coords.ndim != 2 or coords.shape[1] != 3:
        raise DataError(f"{p}: coords must have shape (N, 3), got {coords.shape}")
    if coords.shape[0] == 0:
        raise DataError(f"{p}: the scene is empty (coords has 0 points)")
    if not (np.issubdtype(coords.dtype, np.floating) or np.issubdtype(coords.dtype, np.integer)):
        raise DataError(f"{p}: coords must be numbers, got dtype {coords.dtype}")
    # The check runs on the float32 values the scene keeps: a float64 coordinate beyond
    # ±3.4e38 is finite in the file but inf after the conversion.
    with np.errstate(over="ignore"):
        coords = coords.astype(np.float32)
    _check_finite(p, "coords", coords)
    n = coords.shape[0]
    colors_raw = data[1]
    colors: Optional[np.ndarray] = None
    if not (np.isscalar(colors_raw) or (np.ndim(colors_raw) == 0)):
        c = _as_numpy(colors_raw, p, "colors").astype(np.float32)
        if c.shape != (n, 3):
            raise DataError(f"{p}: colors must have shape ({n}, 3) like coords, got {c.shape}")
        _check_finite(p, "colors", c)
        colors = np.clip((c + 1.0) * 0.5, 0.0, 1.0)
    labels: Optional[np.ndarray] = None
    if data[2] is not None:
        raw = _as_numpy(data[2], p, "labels")
        if raw.shape != (n,):
            raise DataError(f"{p}: labels must have shape ({n},) like coords, got {raw.shape}")
        if np.issubdtype(raw.dtype, np.floating):
            if not np.all(np.isfinite(raw)) or not np.all(raw == np.round(raw)):
                raise DataError(f"{p}: labels must be integers")
        lab = raw.astype(np.int64)
        lab[lab == -100] = IGNORE_INDEX
        if lab.size and (lab.min() < 0 or lab.max() > IGNORE_INDEX):
            raise DataError(f"{p}: labels must be in 0..255, got {lab.min()}..{lab.max()}")
        labels = lab
    return Scene(
        coords,
        colors,
        labels=labels,
        name=name or scene_name_from_path(p),
    )


def write_scene_3d(path: PathLike, scene: Scene) -> Path:
    """Writes ``scene`` as an OpenScene 3D ``.pth`` tuple, atomically.

    Stored as float64 coords, colours in [-1, 1] (or the scalar 0 without colours) and int64
    labels with 255 = ignore (all 255 for a scene without labels).
    """
    coords = scene.points.astype(np.float64)
    colors: Any = 0 if scene.colors is None else scene.colors.astype(np.float64) * 2.0 - 1.0
    labels = (
        np.full(scene.num_points, IGNORE_INDEX, np.int64) if scene.labels is None else scene.labels
    )
    return torch_save((coords, colors, labels), path)


# --- fused features --------------------------------------------------------------------------


def read_fused_features(path: PathLike, num_points: Optional[int] = None) -> FusedFeatures:
    """Reads a fused-feature ``.pt``.

    Accepts OpenScene's dict ``{"feat": (M, C), "mask_full": bool (N,)}`` (``feat`` rows for the
    true entries of ``mask_full``) and the legacy 3-key dict ``{"feat", "mask", "mask_full"}`` of
    the published LSeg features, where ``feat`` has a row per true ``mask_full`` entry and
    ``mask`` (bool over those rows, or their indices) marks the rows that really have a feature;
    ``feat`` of shape (M, C, 1) is squeezed. Tensors or NumPy arrays.

    Returns:
        A :class:`ggsd.fusion.FusedFeatures`: ``features`` (M, C) as stored (float16),
        ``feature_mask`` (N,) bool, ``path``; no view counts (the file has none).

    Args:
        path: the file.
        num_points: N of the scene it belongs to, checked against ``mask_full`` when given.

    Raises:
        DataError: missing keys, wrong shapes or dtypes, or a point count different from
            ``num_points``; the message names the file.
    """
    p = Path(path)
    data = load_verified(p)
    if not isinstance(data, dict) or "feat" not in data or "mask_full" not in data:
        keys = sorted(data) if isinstance(data, dict) else type(data).__name__
        raise DataError(f"{p}: expected a dict with 'feat' and 'mask_full', got {keys}")
    feat = _as_numpy(data["feat"], p, "feat")
    if feat.ndim == 3 and feat.shape[2] == 1:
        feat = feat[..., 0]
    if feat.ndim != 2 or not np.issubdtype(feat.dtype, np.floating):
        raise DataError(f"{p}: feat must be a float (M, C) array, got {feat.dtype} {feat.shape}")
    _check_finite(p, "feat", feat)
    mask_full = _as_numpy(data["mask_full"], p, "mask_full")
    if mask_full.ndim != 1 or mask_full.dtype != np.bool_:
        raise DataError(
            f"{p}: mask_full must be a bool (N,) array, got {mask_full.dtype} {mask_full.shape}"
        )
    if num_points is not None and mask_full.shape[0] != num_points:
        raise DataError(
            f"{p}: mask_full covers {mask_full.shape[0]} points but the scene has {num_points}"
        )
    m = int(mask_full.sum())
    if feat.shape[0] != m:
        raise DataError(f"{p}: feat has {feat.shape[0]} rows but mask_full has {m} true entries")
    mask_full = mask_full.copy()
    if "mask" in data:  # legacy: a visibility mask over the rows of feat
        visible = _as_numpy(data["mask"], p, "mask")
        if visible.dtype != np.bool_:
            idx = visible.astype(np.int64).reshape(-1)
            if idx.size and (idx.min() < 0 or idx.max() >= m):
                raise DataError(f"{p}: mask indices must be in 0..{m - 1}")
            visible = np.zeros(m, bool)
            visible[idx] = True
        if visible.shape != (m,):
            raise DataError(f"{p}: mask must have shape ({m},), got {visible.shape}")
        rows = np.flatnonzero(mask_full)
        mask_full[rows[~visible]] = False
        feat = feat[visible]
    return FusedFeatures(np.ascontiguousarray(feat), mask_full, path=p)


def fused_feature_paths(feature_dir: PathLike, scene_name: str) -> list[Path]:
    """The fused-feature files of a scene: ``<scene>_<k>.pt`` sorted by k, else ``<scene>.pt``."""
    d = Path(feature_dir)
    pattern = re.compile(re.escape(scene_name) + r"_(\d+)\.pt$")
    chunks = []
    if d.is_dir():
        for entry in d.iterdir():
            match = pattern.match(entry.name)
            if match:
                chunks.append((int(match.group(1)), entry))
    if chunks:
        return [p for _, p in sorted(chunks)]
    single = d / f"{scene_name}.pt"
    return [single] if single.is_file() else []


# --- superpoints -----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)  # arrays: identity equality, hashable
class SuperpointFile:
    """Cached superpoints of one scene.

    Attributes:
        superpoint_ids: (N,) int64 superpoint id per point.
        params: the parameters they were computed with (JSON-compatible values).
    """

    superpoint_ids: np.ndarray
    params: dict[str, Any] = field(default_factory=dict)


def write_superpoints(path: PathLike, superpoint_ids: Any, params: dict[str, Any]) -> Path:
    """Writes ``{"superpoint_ids": int64 tensor (N,), "params": JSON string}`` atomically."""
    import torch

    ids = np.asarray(superpoint_ids)
    if ids.ndim != 1 or not np.issubdtype(ids.dtype, np.integer):
        raise DataError(
            f"superpoint_ids must be an integer (N,) array, got {ids.dtype} {ids.shape}"
        )
    try:
        text = json.dumps(params, sort_keys=True)
    except TypeError as err:
        raise DataError(f"superpoint params must be JSON-serialisable: {err}") from None
    return torch_save(
        {"superpoint_ids": torch.from_numpy(ids.astype(np.int64)), "params": text},
        path,
        checksum=True,
    )


def read_superpoints(path: PathLike, num_points: Optional[int] = None) -> SuperpointFile:
    """Reads a superpoint cache file written by :func:`write_superpoints`.

    Args:
        path: the file.
        num_points: N of the scene, checked when given.

    Raises:
        DataError: unreadable or damaged file, ids that are not an (N,) integer array in
            -1..N-1, or a point count different from ``num_points``.
    """
    p = Path(path)
    data = load_verified(p)
    if not isinstance(data, dict) or "superpoint_ids" not in data:
        raise DataError(f"{p}: expected a dict with 'superpoint_ids'")
    ids = _as_numpy(data["superpoint_ids"], p, "superpoint_ids")
    if ids.ndim != 1 or not np.issubdtype(ids.dtype, np.integer):
        raise DataError(
            f"{p}: superpoint_ids must be an integer (N,) array, got {ids.dtype} {ids.shape}"
        )
    if num_points is not None and ids.shape[0] != num_points:
        raise DataError(f"{p}: {ids.shape[0]} superpoint ids but the scene has {num_points}")
    # Ids are 0..K-1 with K <= N (every superpoint has a point); -1 = no superpoint (Euclidean
    # clusters below min_size).
    if ids.size and (ids.min() < -1 or ids.max() >= ids.shape[0]):
        bad = int(np.flatnonzero((ids < -1) | (ids >= ids.shape[0]))[0])
        raise DataError(
            f"{p}: superpoint_ids must be in -1..{ids.shape[0] - 1} (-1 = none), "
            f"got {ids[bad]} at point {bad}"
        )
    try:
        params = json.loads(data.get("params", "{}"))
    except (TypeError, json.JSONDecodeError) as err:
        raise DataError(f"{p}: params is not valid JSON: {err}") from None
    return SuperpointFile(ids.astype(np.int64), params)


# --- the dataset -----------------------------------------------------------------------------


class OpenSceneDataset(Sequence[Scene]):
    """The scenes of one split of an OpenScene-layout dataset, as :class:`Scene` records.

    Args:
        root: the dataset root.
        dataset: dataset prefix, e.g. ``"scannet"``, ``"matterport"``, ``"nuscenes"``.
        split: ``"train"``, ``"val"``, ``"test"``…
        teacher: fused-feature suffix (``"openseg"``, ``"lseg"``) or None for points only.
        superpoints: also read ``<root>/<dataset>_superpoints/<scene>.pt``.
        points_folder: folder of the 3D files relative to root (default ``<dataset>_3d``;
            OpenScene's Matterport K-class sets use e.g. ``matterport_3d_160``).
        features_folder: folder of the features (default ``<dataset>_multiview_<teacher>``).
        skip_missing_features: drop scenes without feature files (OpenScene does this for
            Matterport regions no view sees) instead of raising :class:`DataError`.

    ``dataset[i]`` reads chunk 0 of the features (deterministic); :meth:`load` with a generator
    draws one chunk at random, as training does.
    """

    def __init__(
        self,
        root: PathLike,
        dataset: str,
        split: str,
        teacher: Optional[str] = None,
        *,
        superpoints: bool = False,
        points_folder: Optional[str] = None,
        features_folder: Optional[str] = None,
        skip_missing_features: bool = True,
    ) -> None:
        self.root = Path(root)
        self.dataset = dataset
        self.split = split
        self.teacher = teacher
        self.points_dir = self.root / (points_folder or f"{dataset}_3d") / split
        self.features_dir = (
            None
            if teacher is None
            else self.root / (features_folder or f"{dataset}_multiview_{teacher}")
        )
        self.superpoints_dir = self.root / f"{dataset}_superpoints" if superpoints else None
        if not self.points_dir.is_dir():
            raise DataError(
                f"{self.points_dir}: no such folder (expected <root>/{dataset}_3d/{split})"
            )
        paths = sorted(self.points_dir.glob("*.pth"))
        if not paths:
            raise DataError(f"{self.points_dir}: no .pth scenes")
        self.scene_paths: list[Path] = []
        self.feature_paths: list[list[Path]] = []
        for path in paths:
            chunks: list[Path] = []
            if self.features_dir is not None:
                chunks = fused_feature_paths(self.features_dir, scene_name_from_path(path))
                if not chunks:
                    if skip_missing_features:
                        continue
                    raise DataError(
                        f"{self.features_dir}: no fused features for {scene_name_from_path(path)}"
                    )
            self.scene_paths.append(path)
            self.feature_paths.append(chunks)
        if not self.scene_paths:
            raise DataError(f"{self.features_dir}: no scene of {self.points_dir} has features")

    def __len__(self) -> int:
        return len(self.scene_paths)

    def __getitem__(self, index: int) -> Scene:  # type: ignore[override]
        return self.load(index)

    def __iter__(self) -> Iterator[Scene]:
        for i in range(len(self)):
            yield self.load(i)

    @property
    def names(self) -> list[str]:
        """Scene names, in order."""
        return [scene_name_from_path(p) for p in self.scene_paths]

    def num_chunks(self, index: int) -> int:
        """How many fused-feature files scene ``index`` has (0 without a teacher)."""
        return len(self.feature_paths[index])

    def load(
        self, index: int, rng: Optional[np.random.Generator] = None, *, chunk: Optional[int] = None
    ) -> Scene:
        """Reads scene ``index`` with one chunk of its features.

        Args:
            index: scene index, 0..len-1 (negative counts from the end).
            rng: draws the feature chunk uniformly when given (training).
            chunk: an explicit chunk; default 0 (or the drawn one).
        """
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"scene index {index} out of range for {n} scenes")
        index %= n
        scene = read_scene_3d(self.scene_paths[index])
        chunks = self.feature_paths[index]
        if chunks:
            if chunk is None:
                chunk = int(rng.integers(len(chunks))) if rng is not None else 0
            if not 0 <= chunk < len(chunks):
                raise IndexError(f"chunk {chunk} out of range for {len(chunks)} feature files")
            fused = read_fused_features(chunks[chunk], scene.num_points)
            scene = scene.replace(features=fused.features, feature_mask=fused.feature_mask)
        if self.superpoints_dir is not None:
            sp = read_superpoints(self.superpoints_dir / f"{scene.name}.pt", scene.num_points)
            scene = scene.replace(superpoint_ids=sp.superpoint_ids)
        return scene


__all__ = [
    "SCANNET_SUFFIX",
    "FusedFeatures",
    "OpenSceneDataset",
    "SuperpointFile",
    "features_path",
    "fused_feature_paths",
    "load_verified",
    "read_fused_features",
    "read_scene_3d",
    "read_superpoints",
    "safe_load",
    "scene_3d_path",
    "scene_name_from_path",
    "superpoints_path",
    "write_fused_features",
    "write_scene_3d",
    "write_superpoints",
]
