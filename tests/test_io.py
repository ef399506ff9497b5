"""Atomic writes leave either the old file or the complete new one."""

from __future__ import annotations

import pytest

from ggsd.io import atomic_open, atomic_write_text


def test_failure_keeps_old_file_and_no_temp(tmp_path):
    target = tmp_path / "out.txt"
    atomic_write_text(target, "old")
    with pytest.raises(RuntimeError), atomic_open(target, "w") as f:
        f.write("partial")
        raise RuntimeError("killed")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]


def test_creates_parents(tmp_path):
    target = tmp_path / "a" / "b" / "c.txt"
    atomic_write_text(target, "x")
    assert target.read_text() == "x"


def test_checksum_survives_a_round_trip_and_catches_changes(tmp_path):
    import numpy as np
    import torch

    from ggsd.errors import DataError
    from ggsd.io import CHECKSUM_KEY, torch_save, verify_checksum

    payload = {
        "w": torch.arange(6, dtype=torch.float32).reshape(2, 3),
        "a": np.zeros((0, 3)),
        "meta": [1, 2.5, None, "x", (True,)],
        7: {"nested": torch.tensor(3, dtype=torch.bfloat16)},
    }
    path = torch_save(payload, tmp_path / "f.pt", checksum=True)
    loaded = torch.load(path, weights_only=False)
    assert CHECKSUM_KEY in loaded
    assert verify_checksum(loaded, path).keys() == payload.keys()
    loaded["w"][1, 2] = 5.5
    with pytest.raises(DataError, match=r"f\.pt: checksum mismatch"):
        verify_checksum(loaded, path)
    with pytest.raises(DataError, match="has no ggsd_sha256"):
        verify_checksum({"w": 1}, path, required=True)
    assert verify_checksum({"w": 1}, path) == {"w": 1}
