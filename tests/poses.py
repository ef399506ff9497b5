"""Random camera poses for the projection and fusion tests."""

from __future__ import annotations

import numpy as np


def random_pose(rng: np.random.Generator, distance: float = 3.0, jitter: float = 1.0) -> np.ndarray:
    """(4, 4) world-to-camera: a random rotation, the origin ~``distance`` m in front."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q @ np.diag(np.sign(np.diag(r)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    pose = np.eye(4)
    pose[:3, :3] = q
    pose[:3, 3] = rng.uniform(-jitter, jitter, 3) + np.array([0, 0, distance])
    return pose
