"""A generated (SYNTHETIC) room point cloud for the geometry benchmarks."""

import numpy as np


def generated_room(rng: np.random.Generator, n: int) -> np.ndarray:
    """Uniform samples on a 6 × 5 × 3 m box room with two boxes on the floor (synthetic)."""
    boxes = [((0.0, 0.0, 0.0), (6.0, 5.0, 3.0)), ((1.0, 1.0, 0.0), (2.2, 1.8, 0.75))]
    boxes.append(((3.5, 2.5, 0.0), (4.1, 3.1, 0.9)))
    faces = []
    for lo, hi in boxes:
        lo_a, hi_a = np.array(lo), np.array(hi)
        for axis in range(3):
            for value in (lo_a[axis], hi_a[axis]):
                other = [a for a in range(3) if a != axis]
                area = float(np.prod(hi_a[other] - lo_a[other]))
                faces.append((axis, value, lo_a, hi_a, other, area))
    areas = np.array([f[5] for f in faces])
    per_face = rng.multinomial(n, areas / areas.sum())
    chunks = []
    for (axis, value, lo_a, hi_a, other, _), m in zip(faces, per_face):
        pts = np.empty((m, 3))
        pts[:, axis] = value
        pts[:, other] = rng.uniform(lo_a[other], hi_a[other], size=(m, 2))
        chunks.append(pts)
    return np.concatenate(chunks)
