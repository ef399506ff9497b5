"""What ``ggsd prepare`` computes: superpoint options, fusion presets per dataset, shards.

Everything here is a frozen dataclass or a pure function; nothing touches the disk except the
existence checks of :func:`fusion_options` (frames / features folders).

Fusion presets (:data:`FUSION_PRESETS`) hold the per-dataset constants of the 2D → 3D fusion
(DESIGN.md "Fusion constants", and OpenScene's ``scripts/feature_fusion/*_openseg.py`` where
DESIGN.md gives none). The preset is chosen by the dataset prefix (:func:`preset_for_dataset`)
or by name, and single fields are overridden by keyword (CLI flags). Image sizes (ScanNet
320×240, Matterport 640×512, nuScenes 800×450) are not settings: the frames are projected at
the size of the files read, with intrinsics rescaled to it (:func:`ggsd.data.scannet.iter_frames`).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Optional, Union

from ggsd import geom
from ggsd._types import PathLike
from ggsd.errors import ConfigError, DataError

#: Extractor given as ``"module:factory"`` (a zero-argument callable returning the extractor),
#: resolved inside each worker so that nothing unpicklable crosses processes.
ExtractorSpec = Union[str, Any]


_VCCS = geom.VCCS_DEFAULTS
_OUTDOOR = geom.OUTDOOR_DEFAULTS


@dataclass(frozen=True)
class SuperpointOptions:
    """How superpoints are computed (recorded in each superpoint file).

    The defaults are :data:`ggsd.geom.VCCS_DEFAULTS` and :data:`ggsd.geom.OUTDOOR_DEFAULTS`,
    the ones :func:`ggsd.geom.supervoxels` and :func:`ggsd.geom.outdoor_superpoints` use.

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
    voxel_size: float = _VCCS.voxel_size
    seed_spacing: float = _VCCS.seed_spacing
    search_radius: float = _VCCS.search_radius
    w_color: float = _VCCS.w_color
    w_spatial: float = _VCCS.w_spatial
    w_normal: float = _VCCS.w_normal
    normal_radius: Optional[float] = _VCCS.normal_radius
    adjacency_radius: Optional[float] = _VCCS.adjacency_radius
    plane_threshold: float = _OUTDOOR.plane_threshold
    cluster_radius: float = _OUTDOOR.cluster_radius
    ransac_iterations: int = _OUTDOOR.iterations
    ransac_seed: int = _OUTDOOR.seed

    def __post_init__(self) -> None:
        if self.method not in ("vccs", "outdoor", "none"):
            raise ConfigError(
                f"superpoints must be 'vccs', 'outdoor' or 'none', got {self.method!r}"
            )

    def vccs(self) -> geom.VccsParameters:
        """The VCCS parameters of these options (``dataclasses.asdict``: supervoxels' kwargs)."""
        names = [f.name for f in dataclasses.fields(geom.VccsParameters)]
        return geom.VccsParameters(**{name: getattr(self, name) for name in names})


def _check_int(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ConfigError(f"{name} must be an int >= {minimum}, got {value!r}")
    return value


def _check_float(name: str, value: Any, *, positive: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{name} must be a number, got {value!r}")
    number = float(value)
    if not math.isfinite(number) or number < 0 or (positive and number == 0):
        raise ConfigError(
            f"{name} must be finite and {'> 0' if positive else '>= 0'}, got {value!r}"
        )
    return number


@dataclass(frozen=True)
class FusionPreset:
    """The per-dataset constants of the multi-view fusion (one value per :func:`fuse_scene` knob).

    Attributes:
        name: the preset's key in :data:`FUSION_PRESETS`.
        frame_step: fuse every k-th frame (ScanNet 20; Matterport and nuScenes every view).
        depth_scale: raw depth units per metre of the depth PNGs (ScanNet 1000, Matterport 4000).
        relative_depth_tolerance: occlusion test: a point is visible when its camera depth is
            within this fraction of the depth image's value (ScanNet 0.25, Matterport 0.02).
        border: pixels cut at each image edge (OpenScene: 10 indoors, 5 on nuScenes).
        use_depth: run the occlusion test with the frames' depth images; False (nuScenes: no
            depth) keeps every point in front of the camera (z > 0) inside the image.

    Raises:
        ConfigError: a value out of range (names the field).
    """

    name: str
    frame_step: int
    depth_scale: float
    relative_depth_tolerance: float
    border: int
    use_depth: bool = True

    def __post_init__(self) -> None:
        _check_int("frame_step", self.frame_step, 1)
        object.__setattr__(
            self, "depth_scale", _check_float("depth_scale", self.depth_scale, positive=True)
        )
        object.__setattr__(
            self,
            "relative_depth_tolerance",
            _check_float("relative_depth_tolerance", self.relative_depth_tolerance, positive=False),
        )
        _check_int("border", self.border, 0)
        if not isinstance(self.use_depth, bool):
            raise ConfigError(f"use_depth must be a bool, got {self.use_depth!r}")

    def settings(self) -> dict[str, Any]:
        """The fields as a JSON-ready dict (what a run records beside its features)."""
        return dataclasses.asdict(self)


#: Keys of :class:`FusionPreset` a caller may override (all but ``name``).
PRESET_KEYS = tuple(f.name for f in dataclasses.fields(FusionPreset) if f.name != "name")

#: Fusion presets by name. ``scannet`` follows OpenScene's code (``visibility_threshold =
#: 0.25``), which produced the published features the paper's baseline trains on; the paper's
#: supplement writes 0.2·D, available as ``scannet_paper``. Matterport's frame step and border
#: and nuScenes' border are OpenScene's (``matterport_openseg.py``: every view, 10 px;
#: ``nuscenes_openseg.py``: the 6 cameras of each sample, 5 px, no depth). Frames are read in
#: the ScanNet layout (:func:`ggsd.data.scannet.iter_frames`, which needs ``depth/``); with
#: ``use_depth=False`` the depth images are only dropped, so nuScenes' own 2D layout (per-camera
#: ``K/``, ``pose/`` ``.npy``) must be converted first.
FUSION_PRESETS: dict[str, FusionPreset] = {
    "scannet": FusionPreset("scannet", 20, 1000.0, 0.25, 10),
    "scannet_paper": FusionPreset("scannet_paper", 20, 1000.0, 0.2, 10),
    "matterport": FusionPreset("matterport", 1, 4000.0, 0.02, 10),
    # depth_scale and relative_depth_tolerance are unused without depth; kept at ScanNet's.
    "nuscenes": FusionPreset("nuscenes", 1, 1000.0, 0.25, 5, use_depth=False),
}


def preset_for_dataset(dataset: str) -> str:
    """The preset name of a dataset prefix: its own for ScanNet / Matterport / nuScenes.

    Any other prefix (a user's ``custom`` scans, the synthetic sets) gets ``scannet``: user scans
    come as ScanNet-style RGB-D folders (millimetre depth PNGs, read by
    :func:`ggsd.data.scannet.iter_frames`), and it is what ggsd used before presets existed.
    """
    key = str(dataset).lower()
    if key.startswith("matterport"):
        return "matterport"
    if key.startswith("nuscenes"):
        return "nuscenes"
    return "scannet"


def resolve_preset(dataset: str, preset: Optional[str] = None, **overrides: Any) -> FusionPreset:
    """The fusion settings of a run: the preset (default: the dataset's), then ``overrides``.

    Args:
        dataset: the dataset prefix (chooses the preset when ``preset`` is None).
        preset: a key of :data:`FUSION_PRESETS`, or None.
        **overrides: :data:`PRESET_KEYS` values; a None value keeps the preset's.

    Raises:
        ConfigError: unknown preset or key, or an override out of range (names the key).
    """
    name = preset_for_dataset(dataset) if preset is None else preset
    if name not in FUSION_PRESETS:
        raise ConfigError(f"fusion_preset must be one of {sorted(FUSION_PRESETS)}, got {preset!r}")
    unknown = set(overrides) - set(PRESET_KEYS)
    if unknown:
        raise ConfigError(
            f"unknown fusion settings {sorted(unknown)}; valid: {', '.join(PRESET_KEYS)}"
        )
    given = {k: v for k, v in overrides.items() if v is not None}
    return dataclasses.replace(FUSION_PRESETS[name], **given)


def setting_parser(key: str) -> Callable[[str], Any]:
    """An ``argparse`` ``type=`` for the preset field ``key``: parses and range-checks the text.

    A bad value becomes ``argparse.ArgumentTypeError``, so the message names the flag
    (``argument --border: border must be an int >= 0, got -1``).
    """
    if key not in PRESET_KEYS or key == "use_depth":
        raise ConfigError(f"no command-line parser for {key!r}; valid: {PRESET_KEYS[:-1]}")
    template = FUSION_PRESETS["scannet"]
    integral = isinstance(getattr(template, key), int)

    def parse(text: str) -> Any:
        try:
            value: Any = int(text) if integral else float(text)
        except ValueError:
            kind = "an int" if integral else "a number"
            raise argparse.ArgumentTypeError(f"{key} must be {kind}, got {text!r}") from None
        try:
            resolve_preset("scannet", **{key: value})  # the preset's own range checks
        except ConfigError as err:
            raise argparse.ArgumentTypeError(str(err)) from None
        return value

    parse.__name__ = key
    return parse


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
        preset: the resolved fusion settings (:func:`resolve_preset`; default ScanNet's).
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
    preset: FusionPreset = FUSION_PRESETS["scannet"]
    chunk_points: Optional[int] = None
    chunk_splits: tuple[str, ...] = ("train",)
    seed: int = 0

    @property
    def frame_step(self) -> int:
        """Every k-th frame (the preset's)."""
        return self.preset.frame_step

    @property
    def depth_scale(self) -> float:
        """Raw depth units per metre (the preset's)."""
        return self.preset.depth_scale

    @property
    def relative_depth_tolerance(self) -> float:
        """Occlusion tolerance, fraction of the depth (the preset's)."""
        return self.preset.relative_depth_tolerance

    @property
    def border(self) -> int:
        """Pixels cut at each image edge (the preset's)."""
        return self.preset.border

    def settings(self) -> dict[str, Any]:
        """Every setting that changes the fused files, JSON-ready (recorded with the features).

        The extractor / features source is not part of it: the teacher name identifies it.
        """
        return {
            **self.preset.settings(),
            "chunk_points": self.chunk_points,
            "chunk_splits": list(self.chunk_splits),
            "seed": self.seed,
        }


def parse_shard(text: str) -> tuple[int, int]:
    """``"I/N"`` → ``(I, N)`` with ``0 <= I < N``.

    Raises:
        ConfigError: not of the form ``I/N`` or out of range.
    """
    match = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", str(text))
    if not match:
        raise ConfigError(f"shard must be 'I/N' with integers 0 <= I < N, got {text!r}")
    return check_shard((int(match.group(1)), int(match.group(2))))


def check_shard(shard: Any) -> tuple[int, int]:
    """``(index, count)`` as ints with ``0 <= index < count``.

    Raises:
        ConfigError: not a pair of ints, or out of range.
    """
    try:
        index, count = (int(v) for v in shard)
    except (TypeError, ValueError):
        raise ConfigError(f"shard must be (index, count), got {shard!r}") from None
    if count < 1 or not 0 <= index < count:
        raise ConfigError(f"shard must satisfy 0 <= index < count, got {index}/{count}")
    return index, count


_CHUNK_KEYS = ("chunk_points", "chunk_splits", "seed")


def fusion_options(
    dataset: str,
    frames: Optional[PathLike],
    extractor: Optional[ExtractorSpec],
    features: Optional[PathLike],
    teacher: Optional[str],
    fusion_kwargs: dict[str, Any],
    fusion_preset: Optional[str] = None,
) -> Optional[FusionOptions]:
    """The fusion options of a run, or None without ``frames`` (superpoints only).

    ``fusion_kwargs`` holds :data:`PRESET_KEYS` overrides (None: the preset's) and the chunking
    keys ``chunk_points``, ``chunk_splits``, ``seed``. The preset is resolved (and its overrides
    validated) even without frames, so a bad value fails at once.

    Raises:
        ConfigError: a fusion set-up missing a piece, or a bad setting.
        DataError: the frames / features folder does not exist.
    """
    preset = resolve_preset(
        dataset, fusion_preset, **{k: v for k, v in fusion_kwargs.items() if k in PRESET_KEYS}
    )
    chunking = {k: v for k, v in fusion_kwargs.items() if k in _CHUNK_KEYS}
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
    chunk = chunking.get("chunk_points")
    if chunk is not None and (isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1):
        raise ConfigError(f"chunk_points must be an int >= 1, got {chunk!r}")
    if "chunk_splits" in chunking:
        splits = chunking["chunk_splits"]
        chunking["chunk_splits"] = (splits,) if isinstance(splits, str) else tuple(splits)
    return FusionOptions(
        frames=Path(frames),
        teacher=teacher,
        extractor=extractor,
        features=None if features is None else Path(features),
        preset=preset,
        **chunking,
    )


_SUPERPOINT_KEYS = tuple(
    f.name for f in dataclasses.fields(SuperpointOptions) if f.name != "method"
)
_FUSION_KEYS = (*PRESET_KEYS, *_CHUNK_KEYS)


def split_options(options: dict[str, Any]) -> tuple[SuperpointOptions, dict[str, Any]]:
    """``**options`` of the entry points → superpoint options and the fusion keywords.

    Raises:
        ConfigError: an unknown key (the valid ones are listed).
    """
    unknown = set(options) - set(_SUPERPOINT_KEYS) - set(_FUSION_KEYS)
    if unknown:
        valid = ", ".join(sorted((*_SUPERPOINT_KEYS, *_FUSION_KEYS)))
        raise ConfigError(f"unknown options {sorted(unknown)}; valid: {valid}")
    sp = {k: v for k, v in options.items() if k in _SUPERPOINT_KEYS}
    fu = {k: v for k, v in options.items() if k in _FUSION_KEYS}
    return SuperpointOptions(**sp), fu


__all__ = [
    "FUSION_PRESETS",
    "PRESET_KEYS",
    "ExtractorSpec",
    "FusionOptions",
    "FusionPreset",
    "SuperpointOptions",
    "check_shard",
    "fusion_options",
    "parse_shard",
    "preset_for_dataset",
    "resolve_preset",
    "setting_parser",
    "split_options",
]
