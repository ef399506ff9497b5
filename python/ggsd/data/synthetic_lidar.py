"""SYNTHETIC outdoor benchmark in the nuScenes style: a street, a ray-cast LiDAR sweep, six cameras.

Everything here is synthetic and labelled so; no number computed on it is a nuScenes result.

* :func:`generate_outdoor_scene`: a seeded street as a triangle mesh — road, curbs, sidewalks,
  grass, cars, trucks, pedestrians, barriers, traffic cones, poles, buildings, trees, and a sky
  box — and **one sweep of a spinning LiDAR** ray cast against it (:meth:`ggsd.geom.MeshRaycaster.
  cast_rays`): :class:`LidarSpec` beams (32, elevation −30°…+10°, like nuScenes' Velodyne
  HDL-32E) × azimuth steps, first hit per ray, so the cloud has the sensor's rings, its ~1/r²
  density falloff and its occlusion shadows. Each point's label is its hit triangle's class
  (nuScenes16); there are no colours (nuScenes has none).
* :func:`camera_rig`: six cameras around the ego like nuScenes' (front, front-right, back-right,
  back, back-left, front-left), 70° horizontal field of view.
* :func:`fuse_outdoor`: the simulated 2D teacher of :mod:`ggsd.data.synthetic_teacher` (the
  same :class:`~ggsd.data.synthetic_teacher.SimulatedTeacher`, with nuScenes16's 43 prompt
  names and "sky" as its vocabulary) run on the six rendered views and fused onto the points
  with :func:`ggsd.fusion.fuse` **without depth, so without an occlusion test**, as OpenScene
  fuses nuScenes: points hidden behind a car still receive the car's features.
* :func:`write_synthetic_outdoor_dataset`: all of it in the OpenScene nuScenes layout
  (``synthetic_outdoor_3d/<split>/<scene>.pth`` without colours, one
  ``synthetic_outdoor_multiview_minilm/<scene>.pt`` per scene, outdoor superpoints computed by
  :func:`ggsd.prepare.prepare_dataset`), read by the same training path as real data
  (``configs/synthetic_outdoor.toml``).

Vocabulary: ``face_dataset_ids`` of an outdoor scene index :data:`OUTDOOR_VOCABULARY` (the 43
prompt names, then "sky"); ``face_labels`` map them to nuScenes16 classes (sky → 255). All
randomness comes from seeds.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Optional

import numpy as np
from tqdm.auto import tqdm

from ggsd import geom
from ggsd._types import PathLike
from ggsd.data.labels import IGNORE_INDEX, NUSCENES16
from ggsd.data.openscene import features_path, scene_3d_path, write_fused_features, write_scene_3d
from ggsd.data.synthetic import SyntheticScene, _finish, _jitter, _MeshBuilder
from ggsd.data.synthetic_teacher import (
    SimulatedTeacher,
    SyntheticDataset,
    TeacherNoise,
    _face_normals,
    look_at,
    render_frame,
)
from ggsd.errors import ConfigError
from ggsd.fusion import View, fuse
from ggsd.text import TextEncoder

#: The dataset prefix and teacher name of the synthetic outdoor benchmark's OpenScene layout.
DATASET = "synthetic_outdoor"
TEACHER = "minilm"

#: What the simulated outdoor teacher can say: nuScenes16's 43 prompt names, then the sky.
OUTDOOR_VOCABULARY: tuple[str, ...] = (*NUSCENES16.prompt_names, "sky")
_WORD = {name: i for i, name in enumerate(OUTDOOR_VOCABULARY)}
#: (44,) nuScenes16 class of each vocabulary entry (the sky → 255).
VOCABULARY_TO_CLASS = np.array([*NUSCENES16.prompt_to_class, IGNORE_INDEX], np.int64)

# Base RGB per vocabulary word (cameras only; the LiDAR has no colour).
_COLORS = {
    "road": (0.25, 0.25, 0.27), "curb": (0.55, 0.55, 0.52), "sidewalk": (0.60, 0.58, 0.55),
    "grass": (0.35, 0.50, 0.25), "car": (0.50, 0.10, 0.10), "truck": (0.75, 0.75, 0.78),
    "pedestrian": (0.30, 0.25, 0.40), "barrier": (0.85, 0.85, 0.80),
    "traffic cone": (0.95, 0.45, 0.10), "pole": (0.45, 0.45, 0.45),
    "building": (0.65, 0.60, 0.55), "tree trunk": (0.35, 0.25, 0.15), "tree": (0.20, 0.45, 0.15),
    "sky": (0.55, 0.70, 0.95),
}  # fmt: skip


@dataclass(frozen=True)
class LidarSpec:
    """A spinning LiDAR (defaults: nuScenes' Velodyne HDL-32E at 20 Hz).

    Attributes:
        beams: lasers, evenly spaced in elevation (HDL-32E: 32).
        min_elevation_deg: lowest beam, degrees (HDL-32E: −30.67; −30 here).
        max_elevation_deg: highest beam, degrees (HDL-32E: +10.67; +10 here).
        azimuth_steps: firings per revolution (0.33° at 20 Hz: 1080, ~35k rays per sweep
            before misses; nuScenes sweeps have ~34k points).
        height: sensor height above the road, metres (nuScenes: ~1.84).
        max_range: returns farther than this are dropped, metres (HDL-32E: 70–100).
        range_noise: σ of Gaussian range noise along the ray, metres (HDL-32E: ~0.02); 0 keeps
            every point exactly on the surface.
    """

    beams: int = 32
    min_elevation_deg: float = -30.0
    max_elevation_deg: float = 10.0
    azimuth_steps: int = 1080
    height: float = 1.8
    max_range: float = 70.0
    range_noise: float = 0.0

    def __post_init__(self) -> None:
        if self.beams < 1 or self.azimuth_steps < 1:
            raise ConfigError(
                f"beams and azimuth_steps must be >= 1, got {self.beams}, {self.azimuth_steps}"
            )
        if not -90.0 <= self.min_elevation_deg <= self.max_elevation_deg <= 90.0:
            raise ConfigError(
                "need -90 <= min_elevation_deg <= max_elevation_deg <= 90, got "
                f"{self.min_elevation_deg}, {self.max_elevation_deg}"
            )
        if not self.max_range > 0 or self.range_noise < 0:
            raise ConfigError(
                f"max_range must be > 0 and range_noise >= 0, got {self.max_range}, "
                f"{self.range_noise}"
            )

    @property
    def origin(self) -> np.ndarray:
        """(3,) float64 sensor position, metres (ego at the origin, road at z = 0)."""
        return np.array([0.0, 0.0, self.height])

    def directions(self) -> np.ndarray:
        """(beams · azimuth_steps, 3) float64 unit ray directions, azimuth-major (firing order)."""
        elevation = np.deg2rad(
            np.linspace(self.min_elevation_deg, self.max_elevation_deg, self.beams)
        )
        azimuth = np.arange(self.azimuth_steps) * (2 * np.pi / self.azimuth_steps)
        a, e = np.meshgrid(azimuth, elevation, indexing="ij")
        unit = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1)
        return unit.reshape(-1, 3)


@dataclass(frozen=True, eq=False)  # arrays: identity equality, hashable
class LidarSweep:
    """The returns of one sweep (:func:`lidar_sweep`).

    Attributes:
        points: (N, 3) float32 hit points, world metres.
        triangle_ids: (N,) int64 hit triangle per point.
        ray_ids: (N,) int64 row of the ray in :meth:`LidarSpec.directions`.
        ranges: (N,) float32 distance from the sensor, metres.
    """

    points: np.ndarray
    triangle_ids: np.ndarray
    ray_ids: np.ndarray
    ranges: np.ndarray


def lidar_sweep(
    raycaster: geom.MeshRaycaster, spec: LidarSpec, rng: Optional[np.random.Generator] = None
) -> LidarSweep:
    """Ray casts one sweep of ``spec`` against a mesh; rays that hit nothing give no point.

    Args:
        raycaster: the scene's mesh.
        spec: the sensor.
        rng: draws the range noise (needed when ``spec.range_noise > 0``).
    """
    directions = spec.directions()
    hits = raycaster.cast_rays(spec.origin, directions, max_distance=spec.max_range)
    ray_ids = np.flatnonzero(hits.hit)
    ranges = hits.distances[ray_ids].astype(np.float64)
    if spec.range_noise > 0:
        if rng is None:
            raise ConfigError("range_noise > 0 needs an rng")
        ranges = np.maximum(ranges + rng.normal(0.0, spec.range_noise, ranges.shape), 0.0)
    points = spec.origin + ranges[:, None] * directions[ray_ids]
    return LidarSweep(
        points.astype(np.float32),
        hits.triangle_ids[ray_ids],
        ray_ids,
        ranges.astype(np.float32),
    )


def _street(rng: np.random.Generator, extent: float) -> _MeshBuilder:
    """The street mesh; ``dataset_id`` of every face is its word in the vocabulary."""
    mb = _MeshBuilder()
    e = float(extent)
    w = _WORD
    cols = {k: np.asarray(v) for k, v in _COLORS.items()}
    road = float(rng.uniform(3.5, 5.0))  # half width
    walk = road + float(rng.uniform(2.0, 3.5))
    mb.box((-e, -road, -0.05), (e, road, 0), w["road"], cols["road"], 0)
    for sgn in (-1, 1):
        lo, hi = sorted((sgn * road, sgn * (road + 0.25)))
        mb.box((-e, lo, 0), (e, hi, 0.15), w["curb"], cols["curb"], 0)
        lo, hi = sorted((sgn * (road + 0.25), sgn * walk))
        mb.box((-e, lo, 0), (e, hi, 0.12), w["sidewalk"], cols["sidewalk"], 0)
        lo, hi = sorted((sgn * walk, sgn * e))
        mb.box((-e, lo, -0.05), (e, hi, 0.02), w["grass"], cols["grass"], 0)
    inst = 1
    for _ in range(int(rng.integers(4, 10))):  # cars and trucks on the road
        x = float(rng.uniform(-e + 3, e - 8))
        lane = float(rng.choice([-1, 1])) * road / 2
        if -8 < x < 3 and abs(lane) < 2.5:
            continue  # not on top of the ego car
        truck = rng.random() < 0.25
        word = "truck" if truck else "car"
        length = rng.uniform(6.0, 8.0) if truck else rng.uniform(3.8, 4.8)
        width = rng.uniform(2.2, 2.5) if truck else rng.uniform(1.7, 1.9)
        col = _jitter(rng, tuple(cols[word]), 0.2)
        y0 = lane - width / 2
        if truck:
            mb.box((x, y0, 0.4), (x + 2.0, y0 + width, 2.6), w[word], col * 0.8, inst)
            mb.box((x + 2.2, y0, 0.6), (x + length, y0 + width, 3.4), w[word], col, inst)
        else:
            mb.box((x, y0, 0.25), (x + length, y0 + width, 0.95), w[word], col, inst)
            mb.box((x + 1.0, y0 + 0.1, 0.95), (x + length - 1.0, y0 + width - 0.1, 1.5), w[word],
                   col * 0.8, inst)  # fmt: skip
        inst += 1
    for _ in range(int(rng.integers(3, 9))):  # pedestrians on the sidewalks
        x = float(rng.uniform(-e + 2, e - 2))
        y = float(rng.choice([-1, 1])) * rng.uniform(road + 0.6, walk - 0.4)
        col = _jitter(rng, tuple(cols["pedestrian"]), 0.15)
        mb.box((x - 0.2, y - 0.15, 0.12), (x + 0.2, y + 0.15, 1.75), w["pedestrian"], col, inst)
        inst += 1
    for _ in range(int(rng.integers(0, 3))):  # road works: barriers and traffic cones
        x = float(rng.uniform(-e + 4, e - 6))
        y = float(rng.choice([-1, 1])) * (road - 0.6)
        mb.box((x, y - 0.2, 0), (x + 2.5, y + 0.2, 1.0), w["barrier"], cols["barrier"], inst)
        inst += 1
        for k in range(3):
            cx = x + 3.0 + 0.8 * k
            mb.box((cx - 0.15, y - 0.15, 0), (cx + 0.15, y + 0.15, 0.7), w["traffic cone"],
                   cols["traffic cone"], inst)  # fmt: skip
            inst += 1
    for x in np.arange(-e + rng.uniform(2, 8), e, rng.uniform(10, 16)):  # poles
        for sgn in (-1, 1):
            y = sgn * (road + 0.6)
            mb.box((x - 0.1, y - 0.1, 0.12), (x + 0.1, y + 0.1, 6.0), w["pole"], cols["pole"], inst)
            inst += 1
    for sgn in (-1, 1):  # buildings behind the grass strip, trees in front of them
        x = -e
        while x < e - 4:
            width = float(rng.uniform(8, 18))
            depth = float(rng.uniform(6, 12))
            y0 = sgn * (walk + rng.uniform(3, 6))
            lo, hi = sorted((y0, y0 + sgn * depth))
            col = _jitter(rng, tuple(cols["building"]), 0.1)
            mb.box((x, lo, 0), (min(x + width, e), hi, rng.uniform(6, 15)), w["building"], col,
                   inst)  # fmt: skip
            inst += 1
            x += width + rng.uniform(1, 4)
        for tx in rng.uniform(-e + 2, e - 2, int(rng.integers(3, 8))):
            ty = sgn * (walk + rng.uniform(0.8, 2.5))
            col = _jitter(rng, tuple(cols["tree"]), 0.08)
            mb.box((tx - 0.15, ty - 0.15, 0), (tx + 0.15, ty + 0.15, 2.5), w["tree trunk"],
                   cols["tree trunk"], inst)  # fmt: skip
            r = float(rng.uniform(1.0, 2.0))
            mb.box((tx - r, ty - r, 2.2), (tx + r, ty + r, 2.2 + 1.6 * r), w["tree"], col, inst)
            inst += 1
    return mb


def _sky(mb: _MeshBuilder, half: float, top: float) -> None:
    """Walls and a lid far beyond the LiDAR's range, so cameras see "sky", the LiDAR nothing."""
    c = np.asarray(_COLORS["sky"])
    corners = [(-half, -half), (half, -half), (half, half), (-half, half)]
    for (ax, ay), (bx, by) in zip(corners, corners[1:] + corners[:1]):
        quad = np.array([[ax, ay, -top], [bx, by, -top], [bx, by, top], [ax, ay, top]])
        mb.quad(quad, _WORD["sky"], c, 0)
    lid = np.array([[-half, -half, top], [half, -half, top], [half, half, top], [-half, half, top]])
    mb.quad(lid, _WORD["sky"], c, 0)


def generate_outdoor_scene(
    seed: int,
    *,
    lidar: Optional[LidarSpec] = None,
    extent: float = 40.0,
    color_noise: float = 0.03,
) -> SyntheticScene:
    """A SYNTHETIC street scene and one ray-cast LiDAR sweep of it, deterministic in ``seed``.

    Args:
        seed: the generator's seed.
        lidar: the sensor (default :class:`LidarSpec`: 32 beams, 1080 azimuth steps).
        extent: half-size of the square street, metres (ego at the origin).
        color_noise: σ of the points' colour noise (cameras only; not written, nuScenes has no
            colours).

    Returns:
        The mesh (``face_dataset_ids`` index :data:`OUTDOOR_VOCABULARY`, ``face_labels``
        nuScenes16) and the sweep's points with their hit triangle's label, instance and normal
        (facing the sensor); ``label_set`` ``"nuscenes16"``.
    """
    spec = lidar or LidarSpec()
    rng = np.random.default_rng(seed)
    mb = _street(rng, extent)
    # The sky lies beyond the LiDAR's reach: cameras see it, the sweep never returns from it.
    _sky(mb, max(1.5 * extent, spec.max_range) + 30.0, spec.max_range + 30.0)
    vertices, faces, ids, face_colors, face_inst = mb.build()
    face_labels = VOCABULARY_TO_CLASS[ids]
    caster = geom.MeshRaycaster(vertices, faces)
    sweep = lidar_sweep(caster, spec, rng)
    normals = _face_normals(vertices, faces)[sweep.triangle_ids]
    rays = spec.directions()[sweep.ray_ids]
    normals *= -np.sign((normals * rays).sum(1, keepdims=True) + 1e-12)  # towards the sensor
    return _finish(
        f"synthetic_outdoor_{seed}", vertices, faces, ids, face_labels, face_colors, face_inst,
        len(sweep.points), rng, color_noise, "nuscenes16",
        (sweep.points, sweep.triangle_ids, normals),
    )  # fmt: skip


#: Yaw of nuScenes' six cameras around the ego (degrees, counter-clockwise from the heading):
#: CAM_FRONT, CAM_FRONT_RIGHT, CAM_BACK_RIGHT, CAM_BACK, CAM_BACK_LEFT, CAM_FRONT_LEFT.
CAMERA_YAWS_DEG = (0.0, -55.0, -110.0, 180.0, 110.0, 55.0)
CAMERA_NAMES = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_BACK_RIGHT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_FRONT_LEFT",
)
#: Camera height above the road, metres (nuScenes' cameras sit ~1.5 m up).
CAMERA_HEIGHT = 1.5


def camera_rig(
    image_size: tuple[int, int] = (90, 160), *, fov_deg: float = 70.0
) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """nuScenes-like surround cameras: ``(name, intrinsics (3, 3), camera_to_world (4, 4))``.

    Args:
        image_size: (height, width) of every camera (nuScenes 900×1600, OpenScene fuses at
            450×800; the default is a tenth of the original).
        fov_deg: horizontal field of view (nuScenes' front cameras: ~70°).
    """
    height, width = image_size
    focal = 0.5 * width / np.tan(np.deg2rad(fov_deg) / 2)
    k = geom.intrinsics_matrix(focal, focal, (width - 1) / 2, (height - 1) / 2)
    rig = []
    for name, yaw in zip(CAMERA_NAMES, np.deg2rad(CAMERA_YAWS_DEG)):
        ahead = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        eye = 0.5 * ahead + [0.0, 0.0, CAMERA_HEIGHT]
        rig.append((name, k, look_at(eye, eye + ahead)))
    return rig


def outdoor_teacher(encoder: TextEncoder, noise: Optional[TeacherNoise] = None) -> SimulatedTeacher:
    """The simulated teacher with the outdoor vocabulary (:data:`OUTDOOR_VOCABULARY`).

    Args:
        encoder: text encoder of the feature space.
        noise: difficulty knobs (default :func:`outdoor_noise`).
    """
    return SimulatedTeacher(
        encoder,
        outdoor_noise() if noise is None else noise,
        vocabulary=OUTDOOR_VOCABULARY,
        vocabulary_ids=tuple(range(len(OUTDOOR_VOCABULARY))),
    )


def outdoor_noise() -> TeacherNoise:
    """The indoor :class:`TeacherNoise` defaults, with a grazing threshold for road views.

    From a car's cameras the road is always seen at grazing angles (|cos| ≈ 0.1–0.3 beyond a few
    metres) yet real 2D segmentors label it well, so only steeper angles than indoors count.
    """
    return dataclasses.replace(TeacherNoise(), grazing_cos=0.1)


def fuse_outdoor(
    scene: SyntheticScene,
    teacher: SimulatedTeacher,
    *,
    image_size: tuple[int, int] = (90, 160),
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Renders the six cameras, runs the simulated teacher and fuses it onto the points.

    nuScenes style: no depth, so no occlusion test; points with camera z > 0 that project into
    an image take its features; the result is the plain mean over the cameras.

    Returns:
        ``(features (M, C) float16 of the seen points, mask (N,) bool)``.
    """
    rng = np.random.default_rng([seed, 13])
    systematic = teacher.systematic_errors(scene, rng)
    caster = geom.MeshRaycaster(scene.mesh_vertices, scene.mesh_faces)
    normals = _face_normals(scene.mesh_vertices, scene.mesh_faces)

    def views() -> Iterator[View]:
        for name, k, pose in camera_rig(image_size):
            frame = render_frame(scene, caster, k, pose, image_size, name, normals)
            features = teacher(frame, scene, rng, systematic)
            yield View(features, k, geom.invert_pose(pose), image_size=image_size)

    fused = fuse(scene.points, views(), dtype=np.float16)
    return fused.features, fused.mask


def write_synthetic_outdoor_dataset(
    root: PathLike,
    encoder: TextEncoder,
    *,
    train_scenes: int = 16,
    val_scenes: int = 4,
    lidar: Optional[LidarSpec] = None,
    image_size: tuple[int, int] = (90, 160),
    noise: Optional[TeacherNoise] = None,
    seed: int = 0,
    progress: bool = True,
) -> SyntheticDataset:
    """Writes a SYNTHETIC outdoor benchmark in the OpenScene nuScenes layout under ``root``.

    ``synthetic_outdoor_3d/{train,val}/synthetic_street_<k>.pth`` (points, the scalar 0 for
    colours, nuScenes16 labels), ``synthetic_outdoor_multiview_minilm/<scene>.pt`` (the
    simulated teacher fused from six cameras) and ``synthetic_outdoor_superpoints/<scene>.pt``
    (the outdoor recipe, through :func:`ggsd.prepare.prepare_dataset`). Scenes are seeded by
    ``(seed, index)``; files are written atomically.
    """
    from ggsd.prepare import prepare_dataset

    root = Path(root)
    teacher = outdoor_teacher(encoder, noise)
    names: dict[str, list[str]] = {"train": [], "val": []}
    coverage = []
    jobs = [("train", i) for i in range(train_scenes)] + [
        ("val", train_scenes + i) for i in range(val_scenes)
    ]
    for split, index in tqdm(jobs, desc="synthetic streets", disable=not progress, leave=False):
        scene_seed = seed * 100_003 + index
        synthetic = generate_outdoor_scene(scene_seed, lidar=lidar)
        name = f"synthetic_street_{index:03d}"
        scene = synthetic.to_scene().replace(name=name, colors=None)
        write_scene_3d(scene_3d_path(root, DATASET, split, name), scene)
        features, mask = fuse_outdoor(synthetic, teacher, image_size=image_size, seed=scene_seed)
        write_fused_features(features_path(root, DATASET, TEACHER, name, None), features, mask)
        names[split].append(name)
        coverage.append(float(mask.mean()))
    splits = [s for s in ("train", "val") if names[s]]
    prepare_dataset(root, DATASET, splits=splits, superpoints="outdoor", workers=1, progress=False)
    return SyntheticDataset(
        root, tuple(names["train"]), tuple(names["val"]), float(np.mean(coverage))
    )


__all__ = [
    "CAMERA_HEIGHT",
    "CAMERA_NAMES",
    "CAMERA_YAWS_DEG",
    "DATASET",
    "OUTDOOR_VOCABULARY",
    "TEACHER",
    "VOCABULARY_TO_CLASS",
    "LidarSpec",
    "LidarSweep",
    "camera_rig",
    "fuse_outdoor",
    "generate_outdoor_scene",
    "lidar_sweep",
    "outdoor_noise",
    "outdoor_teacher",
    "write_synthetic_outdoor_dataset",
]
