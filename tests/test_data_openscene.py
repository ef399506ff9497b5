"""OpenScene layout: round trips, the safe loader, malformed files, the dataset."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from ggsd.data import openscene as O
from ggsd.data.scene import Scene
from ggsd.errors import DataError
from ggsd.io import CHECKSUM_KEY


def _scene(rng: np.random.Generator, n: int = 500, colors: bool = True) -> Scene:
    labels = rng.integers(0, 20, n)
    labels[::7] = 255
    return Scene(
        rng.uniform(-3, 3, (n, 3)).astype(np.float32),
        rng.random((n, 3)).astype(np.float32) if colors else None,
        labels=labels,
        name="scene0001_00",
    )


class _Evil:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_malicious_pickle_is_rejected_without_running(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pth"
    torch.save((np.zeros((3, 3)), _Evil(marker), np.zeros(3)), path)
    with pytest.raises(DataError, match=r"evil\.pth"):
        O.safe_load(path)
    with pytest.raises(DataError, match=r"evil\.pth"):
        O.read_scene_3d(path)
    assert not marker.exists()
    # Also inside a features dict.
    torch.save({"feat": torch.zeros(1, 2), "mask_full": _Evil(marker)}, tmp_path / "evil.pt")
    with pytest.raises(DataError, match=r"evil\.pt"):
        O.read_fused_features(tmp_path / "evil.pt")
    assert not marker.exists()


def test_safe_load_accepts_numpy_1_pickles(tmp_path: Path) -> None:
    # The published files were pickled by NumPy 1 (numpy.core.multiarray._reconstruct): rewrite
    # the module names of a NumPy 2 pickle the way NumPy 1 spells them.
    import zipfile

    arr = np.arange(6, dtype=np.float64).reshape(2, 3)
    path = tmp_path / "old.pth"
    torch.save((arr, 0, np.int64(3)), path)
    with zipfile.ZipFile(path) as zf:
        names = zf.namelist()
        blobs = {n: zf.read(n) for n in names}
    pkl = next(n for n in names if n.endswith("data.pkl"))
    assert b"numpy._core.multiarray" in blobs[pkl]
    blobs[pkl] = blobs[pkl].replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
    with zipfile.ZipFile(path, "w") as zf:
        for n in names:
            zf.writestr(n, blobs[n])
    coords, colors, label = O.safe_load(path)
    np.testing.assert_array_equal(coords, arr)
    assert colors == 0 and label == 3


def test_scene_3d_round_trip(tmp_path: Path, rng: np.random.Generator) -> None:
    scene = _scene(rng)
    path = O.write_scene_3d(tmp_path / "scannet_3d" / "val" / "scene0001_00_vh_clean_2.pth", scene)
    coords, colors, _ = O.safe_load(path)  # the raw OpenScene tuple
    assert coords.dtype == np.float64 and colors.min() >= -1 and colors.max() <= 1
    back = O.read_scene_3d(path)
    assert back.name == "scene0001_00"
    np.testing.assert_array_equal(back.points, scene.points)
    np.testing.assert_allclose(back.colors, scene.colors, atol=1e-6)
    np.testing.assert_array_equal(back.labels, scene.labels)
    assert not list(path.parent.glob("*.tmp"))


def test_nuscenes_without_colors_and_minus_100(tmp_path: Path, rng: np.random.Generator) -> None:
    coords = rng.normal(size=(40, 3))
    labels = rng.integers(0, 16, 40).astype(np.float64)
    labels[:5] = -100
    torch.save((coords, 0, labels), tmp_path / "scene-0001.pth")
    s = O.read_scene_3d(tmp_path / "scene-0001.pth")
    assert s.colors is None and s.name == "scene-0001"
    assert (s.labels[:5] == 255).all() and s.labels.dtype == np.int64
    torch.save((coords, 0, labels - 1000), tmp_path / "bad.pth")
    with pytest.raises(DataError, match=r"bad\.pth: labels must be in 0\.\.255"):
        O.read_scene_3d(tmp_path / "bad.pth")
    scene = O.read_scene_3d(O.write_scene_3d(tmp_path / "w.pth", s))
    assert scene.colors is None


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        ((np.zeros((4, 3)), np.zeros((5, 3)), np.zeros(4)), "colors must have shape"),
        ((np.zeros((4, 3)), np.zeros((4, 3)), np.zeros(3)), "labels must have shape"),
        ((np.zeros((4, 2)), 0, np.zeros(4)), "coords must have shape"),
        ((np.full((4, 3), np.nan), 0, np.zeros(4)), "NaN"),
        ({"coords": 1}, "expected a"),
    ],
)
def test_malformed_scene_files(tmp_path: Path, payload, message: str) -> None:
    path = tmp_path / "broken.pth"
    torch.save(payload, path)
    with pytest.raises(DataError, match=rf"broken\.pth.*{message}"):
        O.read_scene_3d(path)


def test_truncated_and_missing_files(tmp_path: Path) -> None:
    path = tmp_path / "t.pth"
    torch.save((np.zeros((4, 3)), 0, np.zeros(4)), path)
    path.write_bytes(path.read_bytes()[:50])
    with pytest.raises(DataError, match=r"t\.pth"):
        O.read_scene_3d(path)
    with pytest.raises(DataError, match="no such file"):
        O.read_scene_3d(tmp_path / "missing.pth")


def test_fused_features_round_trip(tmp_path: Path, rng: np.random.Generator) -> None:
    mask = rng.random(300) < 0.4
    feat = rng.normal(size=(int(mask.sum()), 16)).astype(np.float32)
    path = O.write_fused_features(tmp_path / "s_0.pt", feat, mask)
    raw = O.safe_load(path)
    # OpenScene's two keys, plus the checksum ggsd adds (OpenScene's loader ignores it).
    assert set(raw) == {"feat", "mask_full", CHECKSUM_KEY} and raw["feat"].dtype == torch.float16
    back = O.read_fused_features(path, num_points=300)
    np.testing.assert_array_equal(back.feature_mask, mask)
    np.testing.assert_array_equal(back.features, feat.astype(np.float16))
    with pytest.raises(
        DataError, match=r"s_0\.pt: mask_full covers 300 points but the scene has 301"
    ):
        O.read_fused_features(path, num_points=301)


def test_legacy_three_key_features(tmp_path: Path, rng: np.random.Generator) -> None:
    n = 200
    mask_full = rng.random(n) < 0.5  # the chunk
    m = int(mask_full.sum())
    visible = rng.random(m) < 0.7  # rows with a real feature
    feat = rng.normal(size=(m, 8, 1)).astype(np.float16)  # (M, C, 1) as some published files
    for mask in (torch.from_numpy(visible), np.flatnonzero(visible)):
        torch.save(
            {
                "feat": torch.from_numpy(feat),
                "mask": mask,
                "mask_full": torch.from_numpy(mask_full),
            },
            tmp_path / "legacy_0.pt",
        )
        got = O.read_fused_features(tmp_path / "legacy_0.pt", n)
        expect_mask = np.zeros(n, bool)
        expect_mask[np.flatnonzero(mask_full)[visible]] = True
        np.testing.assert_array_equal(got.feature_mask, expect_mask)
        np.testing.assert_array_equal(got.features, feat[visible, :, 0])


def test_feature_mismatch_errors(tmp_path: Path) -> None:
    torch.save(
        {"feat": torch.zeros(3, 4), "mask_full": torch.ones(5, dtype=torch.bool)}, tmp_path / "x.pt"
    )
    with pytest.raises(DataError, match=r"x\.pt: feat has 3 rows but mask_full has 5"):
        O.read_fused_features(tmp_path / "x.pt")
    torch.save({"feat": torch.zeros(3, 4)}, tmp_path / "y.pt")
    with pytest.raises(DataError, match=r"y\.pt: expected a dict"):
        O.read_fused_features(tmp_path / "y.pt")
    torch.save({"feat": torch.zeros(3, 4), "mask_full": torch.ones(3)}, tmp_path / "z.pt")
    with pytest.raises(DataError, match=r"z\.pt: mask_full must be a bool"):
        O.read_fused_features(tmp_path / "z.pt")


def test_superpoints_round_trip(tmp_path: Path, rng: np.random.Generator) -> None:
    ids = rng.integers(0, 30, 100)
    params = {"method": "vccs", "voxel_size": 0.02, "seed_spacing": 0.5}
    path = O.write_superpoints(tmp_path / "sp" / "a.pt", ids, params)
    got = O.read_superpoints(path, 100)
    np.testing.assert_array_equal(got.superpoint_ids, ids)
    assert got.params == params
    with pytest.raises(DataError, match=r"a\.pt: 100 superpoint ids but the scene has 99"):
        O.read_superpoints(path, 99)


def test_dataset_with_chunks(tmp_path: Path, rng: np.random.Generator) -> None:
    names = ["scene0000_00", "scene0000_01", "scene0002_00"]
    masks = {}
    for name in names:
        scene = _scene(rng, 120).replace(name=name)
        O.write_scene_3d(tmp_path / "scannet_3d" / "train" / f"{name}_vh_clean_2.pth", scene)
        if name == "scene0002_00":
            continue  # no features: skipped, as OpenScene does
        for k in range(3):
            mask = rng.random(120) < 0.3
            masks[name, k] = mask
            O.write_fused_features(
                tmp_path / "scannet_multiview_openseg" / f"{name}_{k}.pt",
                np.full((int(mask.sum()), 4), k, np.float32),
                mask,
            )
        O.write_superpoints(
            tmp_path / "scannet_superpoints" / f"{name}.pt", np.arange(120) // 10, {"m": 1}
        )
    # A near-miss name must not be taken for a chunk of scene0000_0.
    ds = O.OpenSceneDataset(tmp_path, "scannet", "train", "openseg", superpoints=True)
    assert len(ds) == 2 and ds.names == names[:2] and ds.num_chunks(0) == 3
    s = ds[1]
    assert s.name == "scene0000_01"
    np.testing.assert_array_equal(s.feature_mask, masks["scene0000_01", 0])
    assert s.superpoint_ids is not None and s.superpoint_ids.max() == 11
    drawn = {int(ds.load(0, np.random.default_rng(i)).features[0, 0]) for i in range(20)}
    assert drawn == {0, 1, 2}
    a = ds.load(0, np.random.default_rng(5))
    b = ds.load(0, np.random.default_rng(5))
    np.testing.assert_array_equal(a.feature_mask, b.feature_mask)
    np.testing.assert_array_equal(ds.load(0, chunk=2).feature_mask, masks["scene0000_00", 2])
    with pytest.raises(DataError, match="no fused features for scene0002_00"):
        O.OpenSceneDataset(tmp_path, "scannet", "train", "openseg", skip_missing_features=False)
    points_only = O.OpenSceneDataset(tmp_path, "scannet", "train")
    assert len(points_only) == 3 and points_only[2].features is None
    with pytest.raises(DataError, match="no such folder"):
        O.OpenSceneDataset(tmp_path, "scannet", "val")


def test_layout_paths(tmp_path: Path) -> None:
    assert O.scene_3d_path(tmp_path, "scannet", "val", "scene0001_00") == (
        tmp_path / "scannet_3d" / "val" / "scene0001_00_vh_clean_2.pth"
    )
    assert O.scene_3d_path(tmp_path, "nuscenes", "val", "s").name == "s.pth"
    assert O.scene_name_from_path(O.scene_3d_path(tmp_path, "scannet", "val", "x")) == "x"
    assert O.features_path(tmp_path, "scannet", "lseg", "x", 3).name == "x_3.pt"
    assert O.features_path(tmp_path, "nuscenes", "openseg", "x", None) == (
        tmp_path / "nuscenes_multiview_openseg" / "x.pt"
    )
    assert O.superpoints_path(tmp_path, "scannet", "x") == tmp_path / "scannet_superpoints" / "x.pt"


def test_chunk_file_names(tmp_path: Path) -> None:
    for f in ("a_region1_0.pt", "a_region1_10.pt", "a_region1_2.pt", "a_region10_0.pt", "b.pt"):
        (tmp_path / f).write_bytes(b"")
    got = [p.name for p in O.fused_feature_paths(tmp_path, "a_region1")]
    assert got == ["a_region1_0.pt", "a_region1_2.pt", "a_region1_10.pt"]
    assert [p.name for p in O.fused_feature_paths(tmp_path, "b")] == ["b.pt"]
    assert O.fused_feature_paths(tmp_path, "c") == []


from hypothesis import given  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@given(n=st.integers(1, 300), c=st.integers(1, 40), p=st.floats(0.0, 1.0), seed=st.integers(0, 99))
def test_features_round_trip_property(n: int, c: int, p: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    mask = rng.random(n) < p
    feat = rng.normal(size=(int(mask.sum()), c)).astype(np.float32)
    with __import__("tempfile").TemporaryDirectory() as tmp:
        path = O.write_fused_features(Path(tmp) / "f_0.pt", feat, mask)
        back = O.read_fused_features(path, n)
        scene = Scene(
            rng.normal(size=(n, 3)), features=back.features, feature_mask=back.feature_mask
        )
    np.testing.assert_array_equal(back.feature_mask, mask)
    np.testing.assert_array_equal(back.features, feat.astype(np.float16))
    dense = scene.dense_features()
    np.testing.assert_array_equal(dense[~mask], 0)
    np.testing.assert_array_equal(dense[mask], feat.astype(np.float16).astype(np.float32))


# --- bad values in files (issue #17) ---------------------------------------------------------


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_fused_features_with_nan_or_inf_are_refused(tmp_path: Path, bad: float) -> None:
    mask = np.array([True, False, True, True])
    feat = np.ones((3, 4), np.float16)
    feat[2, 1] = bad
    path = tmp_path / "s_0.pt"
    torch.save({"feat": torch.from_numpy(feat), "mask_full": torch.from_numpy(mask)}, path)
    with pytest.raises(DataError, match=r"s_0\.pt: feat must be finite.*row 2"):
        O.read_fused_features(path)


@pytest.mark.parametrize("bad", [-7, -2, 5])
def test_superpoint_ids_out_of_range_are_refused(tmp_path: Path, bad: int) -> None:
    ids = np.array([0, 1, -1, bad, 0], np.int64)  # -1 (no superpoint) is valid
    path = tmp_path / "s.pt"
    torch.save({"superpoint_ids": torch.from_numpy(ids), "params": "{}"}, path)
    with pytest.raises(
        DataError, match=rf"s\.pt: superpoint_ids must be in -1\.\.4.*got {bad} at point 3"
    ):
        O.read_superpoints(path)
    ids[3] = -1
    torch.save({"superpoint_ids": torch.from_numpy(ids), "params": "{}"}, path)
    assert O.read_superpoints(path).superpoint_ids.tolist() == [0, 1, -1, -1, 0]


def test_empty_arrays_are_valid_or_reported_as_empty(tmp_path: Path) -> None:
    # Empty NumPy arrays pickle their data through a GLOBAL ``bytes`` call, which used to be
    # reported as "not plain data".
    path = tmp_path / "s.pt"
    torch.save({"superpoint_ids": np.zeros(0, np.int64), "params": "{}"}, path)
    assert O.read_superpoints(path, num_points=0).superpoint_ids.shape == (0,)
    scene = tmp_path / "empty.pth"
    torch.save((np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64)), scene)
    with pytest.raises(DataError, match=r"empty\.pth: the scene is empty"):
        O.read_scene_3d(scene)
    features = tmp_path / "f_0.pt"
    torch.save({"feat": np.zeros((0, 8), np.float16), "mask_full": np.zeros(5, bool)}, features)
    assert O.read_fused_features(features, 5).features.shape == (0, 8)


def test_coordinates_that_overflow_float32_name_the_file(tmp_path: Path) -> None:
    coords = np.zeros((4, 3))
    coords[1, 2] = 1e39  # finite in float64, inf in float32
    path = tmp_path / "huge.pth"
    torch.save((coords, np.zeros((4, 3)), np.zeros(4, np.int64)), path)
    with pytest.raises(DataError, match=r"huge\.pth: coords must be finite.*row 1"):
        O.read_scene_3d(path)


def test_nan_colors_are_refused(tmp_path: Path) -> None:
    colors = np.zeros((4, 3))
    colors[2, 0] = np.nan  # clipping keeps NaN
    path = tmp_path / "c.pth"
    torch.save((np.zeros((4, 3)), colors, np.zeros(4, np.int64)), path)
    with pytest.raises(DataError, match=r"c\.pth: colors must be finite.*row 2"):
        O.read_scene_3d(path)


def _damage(path: Path, offset_fraction: float = 0.5, size: int = 4096) -> None:
    data = bytearray(path.read_bytes())
    start = max(0, int(len(data) * offset_fraction) - size // 2)
    end = min(len(data), start + size)
    data[start:end] = bytes((b ^ 0x5A) for b in data[start:end])
    path.write_bytes(bytes(data))


def test_damaged_files_written_by_ggsd_are_detected(
    tmp_path: Path, rng: np.random.Generator
) -> None:
    mask = rng.random(20000) < 0.5
    feat = rng.normal(size=(int(mask.sum()), 32)).astype(np.float32)
    path = O.write_fused_features(tmp_path / "s_0.pt", feat, mask)
    _damage(path)
    with pytest.raises(DataError, match=r"s_0\.pt: (checksum mismatch|cannot read)"):
        O.read_fused_features(path)
    sp = O.write_superpoints(tmp_path / "sp.pt", rng.integers(0, 100, 50000), {"a": 1})
    _damage(sp)
    with pytest.raises(DataError, match=r"sp\.pt: (checksum mismatch|cannot read)"):
        O.read_superpoints(sp)


def test_any_torch_load_failure_becomes_data_error(tmp_path: Path) -> None:
    path = tmp_path / "junk.pt"
    path.write_bytes(b"PK\x03\x04" + bytes(range(256)) * 8)
    with pytest.raises(DataError, match=r"junk\.pt"):
        O.safe_load(path)


def test_precomputed_feature_map_with_code_is_a_data_error(tmp_path: Path) -> None:
    from ggsd.fusion import PrecomputedFeatures

    marker = tmp_path / "ran"
    torch.save(_Evil(marker), tmp_path / "0.pt")  # an UnpicklingError used to escape
    with pytest.raises(DataError, match=r"0\.pt.*not plain data"):
        PrecomputedFeatures(tmp_path)
    assert not marker.exists()
