"""Shared fixtures: hypothesis profiles, devices, the optional Open3D oracle."""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import HealthCheck, settings

settings.register_profile("fast", max_examples=30, deadline=None)
settings.register_profile(
    "slow", max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "fast"))


def _devices() -> list[str]:
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is a core dependency
        return ["cpu"]
    return ["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"]


@pytest.fixture(params=_devices())
def device(request: pytest.FixtureRequest) -> str:
    """Every device this machine has: ``cpu``, plus ``cuda`` when present."""
    return request.param


@pytest.fixture(scope="session")
def o3d():
    """Open3D, the test oracle; skipped (with the reason) where its wheel cannot import."""
    try:
        import open3d
    except (ImportError, OSError) as err:  # e.g. libusb-1.0-0 missing on Debian
        pytest.skip(f"open3d unavailable ({err}); on Debian: apt-get install libusb-1.0-0")
    return open3d


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)
