"""SYNTHETIC outdoor scenes in the nuScenes style: streets scanned by one LiDAR sweep.

Everything here is synthetic and labelled so; no number computed on it is a nuScenes result.

* :func:`generate_outdoor_scene`: a seeded street as a triangle mesh — road, curbs, sidewalks,
  grass, cars, trucks, pedestrians, barriers, traffic cones, poles, buildings, trees, and a sky
  box — and **one sweep of a spinning LiDAR** (:func:`ggsd.synthetic.lidar.lidar_sweep`). Each
  point's label is its hit triangle's class (nuScenes16); there are no colours (nuScenes has
  none).
* :func:`box_street_sweep`: a plainer street (ground, box cars, buildings, poles) swept by the
  same LiDAR with a lower field of view, labelled by object (0 = ground): the outdoor superpoint
  fixture.
* :func:`camera_rig`: six cameras around the ego like nuScenes' (front, front-right, back-right,
  back, back-left, front-left), 70° horizontal field of view.

Vocabulary: ``face_dataset_ids`` of an outdoor scene index :data:`OUTDOOR_VOCABULARY` (the 43
prompt names, then "sky"); ``face_labels`` map them to nuScenes16 classes (sky → 255). All
randomness comes from seeds.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from ggsd import geom
from ggsd.data.labels import IGNORE_INDEX, NUSCENES16
from ggsd.errors import ConfigError
from ggsd.synthetic.lidar import LidarSpec, lidar_sweep
from ggsd.synthetic.mesh import (
    LabelledCloud,
    MeshBuilder,
    SyntheticScene,
    face_normals,
    finish_scene,
    jitter_color,
    look_at,
)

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


def _street(rng: np.random.Generator, extent: float) -> MeshBuilder:
    """The street mesh; ``dataset_id`` of every face is its word in the vocabulary."""
    mb = MeshBuilder()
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
        col = jitter_color(rng, tuple(cols[word]), 0.2)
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
        col = jitter_color(rng, tuple(cols["pedestrian"]), 0.15)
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
            col = jitter_color(rng, tuple(cols["building"]), 0.1)
            mb.box((x, lo, 0), (min(x + width, e), hi, rng.uniform(6, 15)), w["building"], col,
                   inst)  # fmt: skip
            inst += 1
            x += width + rng.uniform(1, 4)
        for tx in rng.uniform(-e + 2, e - 2, int(rng.integers(3, 8))):
            ty = sgn * (walk + rng.uniform(0.8, 2.5))
            col = jitter_color(rng, tuple(cols["tree"]), 0.08)
            mb.box((tx - 0.15, ty - 0.15, 0), (tx + 0.15, ty + 0.15, 2.5), w["tree trunk"],
                   cols["tree trunk"], inst)  # fmt: skip
            r = float(rng.uniform(1.0, 2.0))
            mb.box((tx - r, ty - r, 2.2), (tx + r, ty + r, 2.2 + 1.6 * r), w["tree"], col, inst)
            inst += 1
    return mb


def _sky(mb: MeshBuilder, half: float, top: float) -> None:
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
    normals = face_normals(vertices, faces)[sweep.triangle_ids]
    rays = spec.directions()[sweep.ray_ids]
    normals *= -np.sign((normals * rays).sum(1, keepdims=True) + 1e-12)  # towards the sensor
    return finish_scene(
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


def box_street_sweep(
    num_points: int = 35_000, *, seed: int = 0, max_range: float = 50.0
) -> LabelledCloud:
    """A SYNTHETIC street of boxes — ground, parked cars, buildings, poles — and one LiDAR sweep.

    The sensor is :class:`~ggsd.synthetic.lidar.LidarSpec` with 32 beams from −25° to +5°,
    2048 azimuth steps, 1.8 m up, 1 cm range noise. Labels: 0 ground, then one id per object
    (``1 + box index``); colours are constant grey and normals zero (a LiDAR has neither).

    Args:
        num_points: N, returns kept (drawn without replacement; all of them if fewer hit).
        seed: the generator's seed.
        max_range: returns farther than this are dropped, metres.
    """
    if num_points < 1:
        raise ConfigError(f"num_points must be >= 1, got {num_points}")
    rng = np.random.default_rng(seed)
    boxes = []
    for x in np.arange(-40, 41, 8.0):  # parked cars on both sides
        for y in (-4.5, 4.5):
            if rng.random() < 0.6:
                lo = np.array([x + rng.uniform(-1, 1), y - 0.9, 0.0])
                boxes.append((lo, lo + np.array([4.2, 1.8, 1.5])))
    for x in np.arange(-45, 46, 15.0):  # buildings
        for y in (-14.0, 12.0):
            lo = np.array([x, y, 0.0])
            boxes.append((lo, lo + np.array([12.0, 2.0, rng.uniform(6, 15)])))
    for x in np.arange(-35, 36, 10.0):  # poles
        lo = np.array([x + 2.0, 7.0, 0.0])
        boxes.append((lo, lo + np.array([0.25, 0.25, 5.0])))
    mb = MeshBuilder()
    grey = np.full(3, 0.5)
    g = float(max_range) + 1.0  # the ground reaches past every ray's range
    mb.quad(np.array([[-g, -g, 0.0], [g, -g, 0.0], [g, g, 0.0], [-g, g, 0.0]]), 0, grey, 0)
    for i, (lo, hi) in enumerate(boxes):
        mb.box(tuple(lo), tuple(hi), i + 1, grey, i + 1)
    vertices, faces, ids, _, _ = mb.build()
    spec = LidarSpec(
        beams=32,
        min_elevation_deg=-25.0,
        max_elevation_deg=5.0,
        azimuth_steps=2048,
        max_range=max_range,
        range_noise=0.01,
    )
    sweep = lidar_sweep(geom.MeshRaycaster(vertices, faces), spec, rng)
    keep = np.sort(rng.choice(len(sweep.points), size=min(num_points, len(sweep.points)),
                              replace=False))  # fmt: skip
    return LabelledCloud(
        sweep.points[keep],
        np.full((len(keep), 3), 128, np.uint8),
        np.zeros((len(keep), 3), np.float32),
        ids[sweep.triangle_ids[keep]],
    )


__all__ = [
    "CAMERA_HEIGHT",
    "CAMERA_NAMES",
    "CAMERA_YAWS_DEG",
    "OUTDOOR_VOCABULARY",
    "VOCABULARY_TO_CLASS",
    "box_street_sweep",
    "camera_rig",
    "generate_outdoor_scene",
]
