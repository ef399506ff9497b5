"""SYNTHETIC RGB-D frames and a simulated 2D teacher, fused onto points with the real fusion code.

Everything here is synthetic and labelled so: a camera trajectory through a generated room
(:mod:`ggsd.synthetic.rooms`) or the six cameras of a street (:mod:`ggsd.synthetic.streets`),
depth and triangle ids rendered by ray casting the mesh (:func:`ggsd.geom.MeshRaycaster`), shaded
colour images, and a *simulated* open-vocabulary 2D segmentor whose per-pixel feature is the text
embedding of the class it believes it sees. The simulated teacher is wrong the way real 2D
segmentors are (:class:`TeacherNoise`):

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
distillation and self-distillation have something to fix.

* :func:`fuse_synthetic`: a room's trajectory fused **with** depth (occlusion test), as
  OpenScene fuses ScanNet.
* :func:`fuse_outdoor`: the six street cameras, with :func:`outdoor_teacher` (nuScenes16's 43
  prompt names and "sky" as its vocabulary), fused **without depth, so without an occlusion
  test**, as OpenScene fuses nuScenes: points hidden behind a car still receive its features.

:mod:`ggsd.synthetic.dataset` writes either in the OpenScene layout.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Iterator, Optional

import numpy as np

from ggsd import geom
from ggsd.data.labels import PROMPT_TEMPLATE, get_label_set
from ggsd.errors import ConfigError
from ggsd.fusion import View, fuse
from ggsd.synthetic import mesh
from ggsd.synthetic.mesh import SyntheticScene, look_at
from ggsd.synthetic.streets import OUTDOOR_VOCABULARY, camera_rig
from ggsd.text import TextEncoder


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
    normals = mesh.face_normals(scene.mesh_vertices, scene.mesh_faces)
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
        face_normals = mesh.face_normals(scene.mesh_vertices, scene.mesh_faces)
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
    evaluation prompts. The outdoor scenes (:mod:`ggsd.synthetic.streets`) pass their own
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
    return fused.features, fused.feature_mask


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
    normals = mesh.face_normals(scene.mesh_vertices, scene.mesh_faces)

    def views() -> Iterator[View]:
        for name, k, pose in camera_rig(image_size):
            frame = render_frame(scene, caster, k, pose, image_size, name, normals)
            features = teacher(frame, scene, rng, systematic)
            yield View(features, k, geom.invert_pose(pose), image_size=image_size)

    fused = fuse(scene.points, views(), dtype=np.float16)
    return fused.features, fused.feature_mask


__all__ = [
    "SimulatedTeacher",
    "SyntheticFrame",
    "TeacherNoise",
    "fuse_outdoor",
    "fuse_synthetic",
    "outdoor_noise",
    "outdoor_teacher",
    "render_frame",
    "render_frames",
]
