"""Seeded synthetic benchmark inputs: a furnished box room as a triangle mesh, points sampled on
its surface, and cameras inside it (nothing is downloaded)."""

from __future__ import annotations

import numpy as np


def _grid(origin, edge_u, edge_v, spacing):
    """A rectangle split into a grid of quads of about ``spacing`` metres (two triangles each)."""
    origin, edge_u, edge_v = (np.asarray(a, np.float64) for a in (origin, edge_u, edge_v))
    nu = max(1, round(np.linalg.norm(edge_u) / spacing))
    nv = max(1, round(np.linalg.norm(edge_v) / spacing))
    a, b = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="ij")
    vertices = origin + a.reshape(-1, 1) * edge_u + b.reshape(-1, 1) * edge_v
    idx = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
    q0, q1 = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
    q2, q3 = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([q0, q1, q2], 1), np.stack([q0, q2, q3], 1)])
    return vertices, faces


def _box(lo, hi, spacing):
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    dx, dy, dz = np.diag(hi - lo)
    return [
        _grid(lo, dx, dy, spacing),
        _grid(lo + dz, dx, dy, spacing),
        _grid(lo, dx, dz, spacing),
        _grid(lo + dy, dx, dz, spacing),
        _grid(lo, dy, dz, spacing),
        _grid(lo + dx, dy, dz, spacing),
    ]


ROOM = (6.0, 5.0, 3.0)
#: Furniture: (lower corner, upper corner) of boxes standing on the floor.
BOXES = (((1.0, 1.0, 0.0), (2.2, 1.8, 0.8)), ((3.8, 2.8, 0.0), (4.6, 4.2, 1.6)))


def room_mesh(num_triangles: int = 100_000):
    """(vertices (V, 3) float64 m, faces (F, 3) int64), F ≈ ``num_triangles``: a 6 × 5 × 3 m room
    with two boxes, tessellated uniformly."""
    parts = _box((0, 0, 0), ROOM, 1.0) + [p for lo, hi in BOXES for p in _box(lo, hi, 1.0)]
    area = sum(
        np.linalg.norm(np.cross(*(v[f[:, 1:]] - v[f[:, :1]]).transpose(1, 0, 2)), axis=1).sum() / 2
        for v, f in parts
    )
    spacing = np.sqrt(2 * area / num_triangles)
    parts = _box((0, 0, 0), ROOM, spacing) + [p for lo, hi in BOXES for p in _box(lo, hi, spacing)]
    vertices, faces, offset = [], [], 0
    for v, f in parts:
        vertices.append(v)
        faces.append(f + offset)
        offset += len(v)
    return np.concatenate(vertices), np.concatenate(faces).astype(np.int64)


def sample_surface(vertices, faces, n: int, seed: int = 0):
    """(n, 3) float64 points uniformly distributed (area-weighted) on the mesh."""
    rng = np.random.default_rng(seed)
    v0, v1, v2 = (vertices[faces[:, i]] for i in range(3))
    area = np.linalg.norm(np.cross(v1 - v0, v2 - v0), axis=1)
    tri = rng.choice(len(faces), size=n, p=area / area.sum())
    a, b = rng.random(n), rng.random(n)
    flip = a + b > 1
    a[flip], b[flip] = 1 - a[flip], 1 - b[flip]
    return v0[tri] + a[:, None] * (v1 - v0)[tri] + b[:, None] * (v2 - v0)[tri]


def room_cameras(n: int, seed: int = 0):
    """``n`` (4, 4) camera-to-world poses at 1.2–1.8 m, looking roughly horizontally."""
    rng = np.random.default_rng(seed)
    poses = []
    while len(poses) < n:
        position = rng.uniform([0.6, 0.6, 1.2], [ROOM[0] - 0.6, ROOM[1] - 0.6, 1.8])
        if any(
            np.all(position[:2] > np.array(lo[:2]) - 0.3)
            and np.all(position[:2] < np.array(hi[:2]) + 0.3)
            for lo, hi in BOXES
        ):
            continue
        yaw, pitch = rng.uniform(0, 2 * np.pi), rng.uniform(-0.5, 0.1)
        forward = np.array(
            [np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)]
        )
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        pose = np.eye(4)
        pose[:3, :3] = np.stack([right, down, forward], axis=1)
        pose[:3, 3] = position
        poses.append(pose)
    return poses
