"""SYNTHETIC RGB-D frames and a simulated 2D teacher, fused onto points with the real fusion code.

Everything here is synthetic and labelled so: a camera trajectory through a generated room
(:mod:`ggsd.data.synthetic`), depth and triangle ids rendered by ray casting the room's mesh
(:func:`ggsd.geom.MeshRaycaster`), shaded colour images, and a *simulated* open-vocabulary 2D
segmentor whose per-pixel feature is the text embedding of the class it believes it sees. The
simulated teacher is wrong the way real 2D segmentors are (:class:`TeacherNoise`):

* **view-dependent confusions**: in each view, each object is mistaken, with probability
  ``confusion``, for one of the ``confusable`` classes most similar to it in text-embedding
  space (a chair for an armchair/sofa, a desk for a table);
* **boundary bleeding**: the label image is misaligned by up to ``bleed_pixels`` per view, so
  labels spill across object boundaries in image space;
* **grazing angles and dark regions**: pixels seen at ``|cos| < grazing_cos`` or shaded darker
  than ``dark_level`` are wrong with probability ``grazing_error`` / ``dark_error``;
* **systematic errors**: with probability ``systematic`` an object class is, in every view of
  the scene, confused with one similar class (a fixed bias no amount of fusion removes);
* **feature noise**: Gaussian noise of norm ≈ ``feature_noise`` added to every pixel's feature.

The defaults leave clear room between the fused teacher and a perfect segmentation (see the
tests: the fused features score well above chance and well below the ground truth), so that
distillation and self-distillation have something to fix. :func:`write_synthetic_dataset` writes
all of it in the OpenScene layout, so that training reads synthetic and real data the same way.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Optional

import numpy as np
from tqdm.auto import tqdm

from ggsd import geom
from ggsd._types import PathLike
from ggsd.data.labels import PROMPT_TEMPLATE, get_label_set
from ggsd.data.openscene import (
    features_path,
    scene_3d_path,
    superpoints_path,
    write_fused_features,
    write_scene_3d,
    write_superpoints,
)
from ggsd.data.synthetic import SyntheticScene, generate_indoor_scene
from ggsd.errors import ConfigError
from ggsd.fusion import View, fuse
from ggsd.text import TextEncoder

#: The dataset prefix and teacher name of the synthetic benchmark's OpenScene layout.
DATASET = "synthetic"
TEACHER = "minilm"


@dataclass(frozen=True)
class TeacherNoise:
    """Difficulty knobs of the simulated 2D teacher (see the module docstring)."""

    confusion: float = 0.3
    confusable: int = 3
    bleed_pixels: int = 3
    grazing_cos: float = 0.3
    grazing_error: float = 0.5
    dark_level: float = 0.3
    dark_error: float = 0.5
    systematic: float = 0.15
    feature_noise: float = 0.6


@dataclass(frozen=True)
class SyntheticFrame:
    """One SYNTHETIC RGB-D frame: what a scanner would record, plus the rendered triangle ids."""

    name: str
    color: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres, 0 = no surface
    triangle_ids: np.ndarray  # (H, W) int64, -1 = no surface
    shading: np.ndarray  # (H, W) float32 in [0, 1]
    cosine: np.ndarray  # (H, W) float32 |cos| between view ray and surface normal
    intrinsics: np.ndarray  # (3, 3)
    camera_to_world: np.ndarray  # (4, 4)

    @property
    def world_to_camera(self) -> np.ndarray:
        """(4, 4) inverse of the pose."""
        return geom.invert_pose(self.camera_to_world)


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(4, 4) camera-to-world pose at ``eye`` looking at ``target`` (x right, y down, z ahead)."""
    forward = target - eye
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-6:  # looking straight up or down
        right = np.array([1.0, 0.0, 0.0])
    right = right / np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, forward], axis=1)
    pose[:3, 3] = eye
    return pose


def _face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    v = vertices[faces].astype(np.float64)
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def render_frames(
    scene: SyntheticScene,
    num_frames: int = 15,
    image_size: tuple[int, int] = (120, 160),
    *,
    seed: int = 0,
    raycaster: Optional[geom.MeshRaycaster] = None,
) -> Iterator[SyntheticFrame]:
    """A seeded camera trajectory through the room, rendered by ray casting its mesh."""
    rng = np.random.default_rng([seed, 7])
    height, width = image_size
    focal = 0.9 * width  # ~58° horizontal field of view, like ScanNet's colour camera
    k = geom.intrinsics_matrix(focal, focal, (width - 1) / 2, (height - 1) / 2)
    caster = raycaster or geom.MeshRaycaster(scene.mesh_vertices, scene.mesh_faces)
    normals = _face_normals(scene.mesh_vertices, scene.mesh_faces)
    low, high = scene.points.min(0), scene.points.max(0)
    for i in range(num_frames):
        eye = np.array(
            [
                rng.uniform(low[0] + 0.2 * (high[0] - low[0]), high[0] - 0.2 * (high[0] - low[0])),
                rng.uniform(low[1] + 0.2 * (high[1] - low[1]), high[1] - 0.2 * (high[1] - low[1])),
                rng.uniform(1.2, 1.8),
            ]
        )
        target = scene.points[rng.integers(len(scene.points))].astype(np.float64)
        if np.linalg.norm(target - eye) < 0.5:
            target = eye + np.array([1.0, 0.0, -0.5])
        yield render_frame(scene, caster, k, look_at(eye, target), image_size, f"{i:06d}", normals)


def render_frame(
    scene: SyntheticScene,
    raycaster: geom.MeshRaycaster,
    intrinsics: np.ndarray,
    camera_to_world: np.ndarray,
    image_size: tuple[int, int],
    name: str,
    face_normals: Optional[np.ndarray] = None,
) -> SyntheticFrame:
    """One view of ``scene`` ray cast from ``camera_to_world``: depth, ids, shading, colour.

    Args:
        scene: the scene (its mesh is ``raycaster``'s).
        raycaster: the scene mesh's ray caster (built once per scene).
        intrinsics: (3, 3) K in pixels of ``image_size``.
        camera_to_world: (4, 4) pose (x right, y down, z ahead), metres.
        image_size: (height, width).
        name: the frame's name.
        face_normals: (F, 3) unit face normals (computed when not given).
    """
    height, width = image_size
    k, pose = intrinsics, camera_to_world
    if face_normals is None:
        face_normals = _face_normals(scene.mesh_vertices, scene.mesh_faces)
    light = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    render = raycaster.render_depth(k, geom.invert_pose(pose), image_size)
    hit = render.triangle_ids >= 0
    tri = np.where(hit, render.triangle_ids, 0)
    n = face_normals[tri]
    lambert = np.abs(n @ light)
    shading = np.where(hit, 0.25 + 0.75 * lambert, 0.0).astype(np.float32)
    # Per-pixel view rays in world coordinates, for the grazing-angle test.
    rows, cols = np.mgrid[0:height, 0:width]
    rays = np.stack(
        [(cols - k[0, 2]) / k[0, 0], (rows - k[1, 2]) / k[1, 1], np.ones_like(rows, float)], -1
    )
    rays = rays @ pose[:3, :3].T
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    cosine = np.where(hit, np.abs((rays * n).sum(-1)), 0.0).astype(np.float32)
    color = scene.face_colors[tri].astype(np.float64) * shading[..., None]
    color = np.where(hit[..., None], color, 0.0)
    return SyntheticFrame(
        name=name,
        color=np.clip(color * 255.0, 0, 255).astype(np.uint8),
        depth=render.depth.astype(np.float32),
        triangle_ids=render.triangle_ids,
        shading=shading,
        cosine=cosine,
        intrinsics=k,
        camera_to_world=pose,
    )


@dataclass
class SimulatedTeacher:
    """A simulated open-vocabulary 2D segmentor (SYNTHETIC; see the module docstring).

    Its vocabulary is NYU40 by default (the class of each mesh face of an indoor room), embedded
    with ``encoder`` and the prompt template, so its features live in the same space as the
    evaluation prompts. The outdoor scenes (:mod:`ggsd.data.synthetic_lidar`) pass their own
    vocabulary (nuScenes16's prompt names and the sky).

    Args:
        encoder: text encoder of the feature space (MiniLM for the synthetic benchmark).
        noise: the difficulty knobs.
        template: prompt template.
        stride: feature map subsampling of the image (2: half resolution, as LSeg).
        vocabulary: the names the teacher can say (default: NYU40's 40 classes).
        vocabulary_ids: the value of ``scene.face_dataset_ids`` that stands for each name
            (default: the NYU40 ids 1..40).
    """

    encoder: TextEncoder
    noise: TeacherNoise = field(default_factory=TeacherNoise)
    template: str = PROMPT_TEMPLATE
    stride: int = 2
    vocabulary: Optional[tuple[str, ...]] = None
    vocabulary_ids: Optional[tuple[int, ...]] = None

    def __post_init__(self) -> None:
        nyu40 = get_label_set("nyu40")
        self.names = list(nyu40.class_names if self.vocabulary is None else self.vocabulary)
        ids = nyu40.dataset_ids if self.vocabulary_ids is None else self.vocabulary_ids
        self.ids = np.asarray(ids, np.int64)
        if self.ids.shape != (len(self.names),) or (self.ids < 0).any():
            raise ConfigError(
                f"vocabulary_ids must be {len(self.names)} non-negative ids, got {self.ids.shape}"
            )
        self.embeddings = self.encoder.embed(self.names, self.template).numpy().astype(np.float32)
        self.embeddings_t = np.ascontiguousarray(self.embeddings.T)
        similarity = self.embeddings @ self.embeddings.T
        np.fill_diagonal(similarity, -np.inf)
        self.similar = np.argsort(-similarity, axis=1)[:, : self.noise.confusable]
        self.index_of_id = np.full(int(self.ids.max()) + 1, 0, np.int64)
        self.index_of_id[self.ids] = np.arange(len(self.ids))

    @property
    def channels(self) -> int:
        """Feature width C."""
        return int(self.embeddings.shape[1])

    def systematic_errors(self, scene: SyntheticScene, rng: np.random.Generator) -> np.ndarray:
        """(V,) vocabulary index → the one the teacher always sees instead, for this scene."""
        table = np.arange(len(self.names))
        for c in np.unique(self.index_of_id[scene.face_dataset_ids]):
            if rng.random() < self.noise.systematic:
                table[c] = self.similar[c, rng.integers(self.similar.shape[1])]
        return table

    def __call__(
        self,
        frame: SyntheticFrame,
        scene: SyntheticScene,
        rng: np.random.Generator,
        systematic: np.ndarray,
    ) -> np.ndarray:
        """(C, H / stride, W / stride) float32 features of ``frame``."""
        noise = self.noise
        hit = frame.triangle_ids >= 0
        tri = np.where(hit, frame.triangle_ids, 0)
        truth = systematic[self.index_of_id[scene.face_dataset_ids[tri]]]
        # View-dependent confusion of whole objects.
        instances = scene.face_instances[tri]
        believed = truth.copy()
        for inst in np.unique(instances[hit]):
            if rng.random() < noise.confusion:
                region = hit & (instances == inst)
                cls = int(np.bincount(truth[region]).argmax())
                believed[region] = self.similar[cls, rng.integers(self.similar.shape[1])]
        # Boundary bleeding: the label image is misaligned against the geometry.
        if noise.bleed_pixels > 0:
            dy, dx = rng.integers(-noise.bleed_pixels, noise.bleed_pixels + 1, size=2)
            believed = np.roll(believed, (int(dy), int(dx)), axis=(0, 1))
        # Grazing angles and dark pixels: random confusions.
        wrong = (frame.cosine < noise.grazing_cos) & (rng.random(hit.shape) < noise.grazing_error)
        wrong |= (frame.shading < noise.dark_level) & (rng.random(hit.shape) < noise.dark_error)
        random_class = self.similar[believed, rng.integers(self.similar.shape[1], size=hit.shape)]
        believed = np.where(wrong, random_class, believed)
        # Like LSeg's, the feature map has half the image resolution (fusion samples it at the
        # scaled pixel coordinates).
        believed = believed[:: self.stride, :: self.stride]
        features = np.take(self.embeddings_t, believed, axis=1)  # (C, h, w)
        if noise.feature_noise > 0:
            sigma = np.float32(noise.feature_noise / np.sqrt(self.channels))
            features += rng.standard_normal(features.shape, dtype=np.float32) * sigma
        return features


def fuse_synthetic(
    scene: SyntheticScene,
    teacher: SimulatedTeacher,
    *,
    num_frames: int = 15,
    image_size: tuple[int, int] = (120, 160),
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Renders a trajectory, runs the simulated teacher and fuses it onto the scene's points.

    Returns:
        ``(features (M, C) float16 of the seen points, mask (N,) bool)``.
    """
    rng = np.random.default_rng([seed, 11])
    systematic = teacher.systematic_errors(scene, rng)

    def views() -> Iterator[View]:
        for frame in render_frames(scene, num_frames, image_size, seed=seed):
            yield View(
                teacher(frame, scene, rng, systematic),
                frame.intrinsics,
                frame.world_to_camera,
                depth=frame.depth,
            )

    fused = fuse(scene.points, views(), relative_depth_tolerance=0.05, dtype=np.float16)
    return fused.features, fused.mask


@dataclass(frozen=True)
class SyntheticDataset:
    """What :func:`write_synthetic_dataset` wrote."""

    root: Path
    train: tuple[str, ...]
    val: tuple[str, ...]
    coverage: float  # mean share of points seen by at least one view


def write_synthetic_dataset(
    root: PathLike,
    encoder: TextEncoder,
    *,
    train_scenes: int = 16,
    val_scenes: int = 4,
    num_points: int = 20_000,
    num_frames: int = 15,
    image_size: tuple[int, int] = (120, 160),
    noise: Optional[TeacherNoise] = None,
    superpoint_voxel_size: float = 0.1,
    superpoint_color_weight: float = 1.0,
    ceiling: bool = False,
    seed: int = 0,
    progress: bool = True,
) -> SyntheticDataset:
    """Writes a SYNTHETIC indoor benchmark in the OpenScene layout under ``root``.

    ``synthetic_3d/{train,val}/synthetic_room_<k>.pth`` (points, colours in [-1, 1], ScanNet20
    labels), ``synthetic_multiview_minilm/<scene>_0.pt`` (the simulated teacher fused onto the
    points) and ``synthetic_superpoints/<scene>.pt`` (VCCS). Scenes are seeded by
    ``(seed, index)``; files are written atomically. The rooms are *scanned*: only surfaces in
    line of sight of a hand-held scan are sampled
    (:func:`ggsd.data.synthetic.generate_indoor_scene`), and, as in most ScanNet scans, without a
    ceiling unless ``ceiling``.

    ``superpoint_voxel_size`` (metres) is VCCS's voxel: it must not be finer than the point
    spacing, or the 26-neighbour adjacency falls apart and superpoints stop following surfaces.
    The default 0.1 suits the benchmark's 10k–20k-point rooms (5–9 cm spacing): on 10k-point
    rooms the superpoints' label purity is 0.95 at 0.1 m against 0.90 at 0.05 m; the paper's
    0.02 m is for ScanNet's 2–4 cm vertex spacing. ``superpoint_color_weight`` is VCCS's
    ``w_color``: doors, windows and pictures lie in their wall's plane and differ from it only in
    colour. Measured on the benchmark's 16 training rooms, with the generator's normals: purity
    0.957 at ``w_color`` 0.2 (PCL's default) against 0.967 at 1.0, and the superpoint vote of a
    60-epoch geometry-guided model's predictions — stage 2's pseudo-labels — loses 1.4 mIoU
    against its raw argmax at 0.2 (55.9 → 54.5: door 77.7 → 68.3, window 83.2 → 71.4) but gains
    1.0 at 1.0 (→ 56.9).
    """
    root = Path(root)
    teacher = SimulatedTeacher(encoder, noise or TeacherNoise())
    names: dict[str, list[str]] = {"train": [], "val": []}
    coverage = []
    jobs = [("train", i) for i in range(train_scenes)] + [
        ("val", train_scenes + i) for i in range(val_scenes)
    ]
    for split, index in tqdm(jobs, desc="synthetic scenes", disable=not progress, leave=False):
        scene_seed = seed * 100_003 + index
        synthetic = generate_indoor_scene(scene_seed, num_points, ceiling=ceiling)
        name = f"synthetic_room_{index:03d}"
        scene = synthetic.to_scene().replace(name=name)
        write_scene_3d(scene_3d_path(root, DATASET, split, name), scene)
        features, mask = fuse_synthetic(
            synthetic, teacher, num_frames=num_frames, image_size=image_size, seed=scene_seed
        )
        write_fused_features(features_path(root, DATASET, TEACHER, name, 0), features, mask)
        params = {
            "method": "vccs",
            "voxel_size": superpoint_voxel_size,
            "seed_spacing": 0.5,
            "w_color": superpoint_color_weight,
        }
        ids = geom.vccs(
            scene.points,
            scene.colors,
            scene.normals,
            voxel_size=superpoint_voxel_size,
            w_color=superpoint_color_weight,
        )
        write_superpoints(superpoints_path(root, DATASET, name), ids, params)
        names[split].append(name)
        coverage.append(float(mask.mean()))
    return SyntheticDataset(
        root, tuple(names["train"]), tuple(names["val"]), float(np.mean(coverage))
    )
