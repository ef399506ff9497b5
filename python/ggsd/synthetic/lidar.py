"""ONE SYNTHETIC spinning LiDAR: a sweep ray cast against a triangle mesh.

* :class:`LidarSpec`: the sensor (default nuScenes' Velodyne HDL-32E: 32 beams, −30°…+10°).
* :func:`lidar_sweep`: one sweep, first hit per ray (:meth:`ggsd.geom.MeshRaycaster.cast_rays`),
  so the cloud has the sensor's rings, its ~1/r² density falloff and its occlusion shadows.

The streets of :mod:`ggsd.synthetic.streets` are scanned with it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from ggsd import geom
from ggsd.errors import ConfigError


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


__all__ = ["LidarSpec", "LidarSweep", "lidar_sweep"]
