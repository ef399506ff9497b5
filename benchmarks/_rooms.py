"""Small seeded generators of labelled test scenes for the superpoint tests and benchmark.

* :func:`room`: an indoor room (floor, four walls, box furniture with distinct labels and
  colours), points sampled uniformly on the visible surfaces, with face normals.
* :func:`lidar_sweep`: a spinning-LiDAR-like scan of a street (ground plane, box cars and
  buildings, thin poles), by casting rays from a sensor 1.8 m above the ground.

Kept compact on purpose; ``ggsd.data.synthetic`` may replace it later.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# ScanNet20-style ids (only their distinctness matters here).
WALL, FLOOR, CABINET, BED, CHAIR, SOFA, TABLE, BOOKSHELF, BOX = 1, 2, 3, 4, 5, 6, 7, 10, 39


@dataclass(frozen=True)
class Scene:
    """A labelled point cloud: points (N, 3) float32 m, colors (N, 3) uint8, normals (N, 3)
    float32 unit, labels (N,) int64."""

    points: np.ndarray
    colors: np.ndarray
    normals: np.ndarray
    labels: np.ndarray


def _box_faces(lo, hi, skip_bottom=True):
    """(origin, u, v, normal) of the faces of an axis-aligned box."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    size = hi - lo
    faces = []
    for axis in range(3):
        a, b = [i for i in range(3) if i != axis]
        for side, corner in ((-1, lo), (1, hi)):
            if skip_bottom and axis == 2 and side == -1:
                continue
            origin = lo.copy()
            origin[axis] = corner[axis]
            u = np.zeros(3)
            u[a] = size[a]
            v = np.zeros(3)
            v[b] = size[b]
            normal = np.zeros(3)
            normal[axis] = side
            faces.append((origin, u, v, normal))
    return faces


def room(
    num_points: int = 200_000,
    *,
    size: tuple[float, float, float] = (6.0, 5.0, 2.8),
    seed: int = 0,
    color_noise: float = 8.0,
    position_noise: float = 0.002,
) -> Scene:
    """A room of ``size`` metres with furniture, ``num_points`` surface points.

    Furniture boxes are placed at fixed fractions of the room size (so a smaller room is a
    scaled copy); a small box stands on the table. Hidden surfaces (the floor under furniture,
    faces inside another box) are not sampled.
    """
    rng = np.random.default_rng(seed)
    w, d, h = size
    s = min(w / 6.0, d / 5.0)  # furniture scale

    def at(fx, fy, sx, sy, sz, z0=0.0):
        lo = np.array([fx * w, fy * d, z0])
        return lo, lo + np.array([sx * s, sy * s, sz * s])

    boxes = [  # (lo, hi, label, rgb)
        (*at(0.02, 0.05, 2.0, 1.6, 0.55), BED, (200, 60, 60)),
        (*at(0.55, 0.5, 1.4, 0.8, 0.75), TABLE, (150, 100, 50)),
        (*at(0.52, 0.3, 0.45, 0.45, 0.9), CHAIR, (40, 160, 60)),
        (*at(0.8, 0.02, 0.5, 1.8, 0.8), CABINET, (220, 200, 60)),
        (*at(0.05, 0.8, 2.0, 0.8, 0.7), SOFA, (60, 80, 200)),
        (*at(0.45, 0.88, 0.9, 0.35, 1.9), BOOKSHELF, (120, 60, 160)),
    ]
    table = boxes[1]
    lo_small = np.array([table[0][0] + 0.3 * s, table[0][1] + 0.2 * s, table[1][2]])
    boxes.append((lo_small, lo_small + np.array([0.3, 0.25, 0.2]) * s, BOX, (240, 130, 200)))

    surfaces = [  # (origin, u, v, normal, label, rgb)
        (
            np.zeros(3),
            np.array([w, 0, 0]),
            np.array([0, d, 0]),
            np.array([0, 0, 1.0]),
            FLOOR,
            (170, 170, 160),
        ),
        (
            np.zeros(3),
            np.array([w, 0, 0]),
            np.array([0, 0, h]),
            np.array([0, 1.0, 0]),
            WALL,
            (230, 225, 215),
        ),
        (
            np.array([0, d, 0]),
            np.array([w, 0, 0]),
            np.array([0, 0, h]),
            np.array([0, -1.0, 0]),
            WALL,
            (225, 230, 215),
        ),
        (
            np.zeros(3),
            np.array([0, d, 0]),
            np.array([0, 0, h]),
            np.array([1.0, 0, 0]),
            WALL,
            (215, 225, 230),
        ),
        (
            np.array([w, 0, 0]),
            np.array([0, d, 0]),
            np.array([0, 0, h]),
            np.array([-1.0, 0, 0]),
            WALL,
            (230, 215, 225),
        ),
    ]
    for lo, hi, label, rgb in boxes:
        for origin, u, v, normal in _box_faces(lo, hi):
            surfaces.append((origin, u, v, normal, label, rgb))

    areas = np.array([np.linalg.norm(np.cross(u, v)) for _, u, v, *_ in surfaces])
    draw = rng.multinomial(int(num_points * 1.35), areas / areas.sum())
    chunks = []
    for (origin, u, v, normal, label, rgb), k in zip(surfaces, draw):
        ab = rng.random((k, 2))
        p = origin + ab[:, :1] * u + ab[:, 1:] * v
        chunks.append((p, np.repeat(normal[None], k, 0), np.full(k, label), np.tile(rgb, (k, 1))))
    points = np.concatenate([c[0] for c in chunks])
    normals = np.concatenate([c[1] for c in chunks])
    labels = np.concatenate([c[2] for c in chunks])
    rgb = np.concatenate([c[3] for c in chunks]).astype(float)
    # Hidden: strictly inside (or on the bottom/contact face of) a box of another object.
    visible = np.ones(len(points), bool)
    for lo, hi, label, _ in boxes:
        inside = np.all((points > lo - 1e-9) & (points < hi - 1e-9), axis=1)
        inside |= np.all(points[:, :2] > lo[:2], axis=1) & np.all(points[:, :2] < hi[:2], axis=1)
        inside &= (points[:, 2] >= lo[2] - 1e-9) & (points[:, 2] < hi[2] - 1e-9)
        visible &= ~(inside & (labels != label))
    keep = np.flatnonzero(visible)
    keep = np.sort(rng.choice(keep, size=min(num_points, len(keep)), replace=False))
    points = points[keep] + rng.normal(0, position_noise, (len(keep), 3))
    colors = np.clip(rgb[keep] + rng.normal(0, color_noise, (len(keep), 3)), 0, 255)
    return Scene(
        points.astype(np.float32),
        colors.astype(np.uint8),
        normals[keep].astype(np.float32),
        labels[keep].astype(np.int64),
    )


def _ray_boxes(directions, origin, boxes):
    """Nearest hit distance of rays against axis-aligned boxes (slab method), inf if none."""
    best = np.full(len(directions), np.inf)
    which = np.full(len(directions), -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / directions
        for i, (lo, hi) in enumerate(boxes):
            t1 = (lo - origin) * inv
            t2 = (hi - origin) * inv
            near = np.nanmax(np.minimum(t1, t2), axis=1)
            far = np.nanmin(np.maximum(t1, t2), axis=1)
            hit = (far >= near) & (near > 0) & (near < best)
            best[hit] = near[hit]
            which[hit] = i
    return best, which


def lidar_sweep(num_points: int = 35_000, *, seed: int = 0, max_range: float = 50.0) -> Scene:
    """A 32-beam LiDAR-like sweep of a street: ground, cars, buildings and poles.

    Labels: 0 ground, then one id per object (``1 + box index``). Colours are constant grey and
    normals are zero (a LiDAR has neither); ``num_points`` rays that hit something are kept.
    """
    rng = np.random.default_rng(seed)
    sensor = np.array([0.0, 0.0, 1.8])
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
    elevations = np.deg2rad(np.linspace(-25.0, 5.0, 32))
    azimuths = np.linspace(0, 2 * np.pi, 2048, endpoint=False)
    el, az = np.meshgrid(elevations, azimuths, indexing="ij")
    directions = np.stack(
        [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1
    ).reshape(-1, 3)
    t_box, which = _ray_boxes(directions, sensor, boxes)
    with np.errstate(divide="ignore"):
        t_ground = np.where(directions[:, 2] < 0, -sensor[2] / directions[:, 2], np.inf)
    t = np.minimum(t_box, t_ground)
    labels = np.where(t_box < t_ground, which + 1, 0)
    hit = np.flatnonzero(t < max_range)
    hit = np.sort(rng.choice(hit, size=min(num_points, len(hit)), replace=False))
    r = t[hit] + rng.normal(0, 0.01, len(hit))
    points = sensor + directions[hit] * r[:, None]
    return Scene(
        points.astype(np.float32),
        np.full((len(hit), 3), 128, np.uint8),
        np.zeros((len(hit), 3), np.float32),
        labels[hit].astype(np.int64),
    )
