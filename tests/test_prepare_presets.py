"""Fusion presets of ``ggsd prepare``: per-dataset constants, CLI overrides, recorded settings.

Scenes and frames are generated (SYNTHETIC): a small room, four depth frames rendered from its
mesh, random per-frame feature maps.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ggsd import fusion, geom
from ggsd.cli import main
from ggsd.data import scannet
from ggsd.data.openscene import (
    features_path,
    read_fused_features,
    read_scene_3d,
    scene_3d_path,
    superpoints_path,
    write_scene_3d,
)
from ggsd.errors import ConfigError
from ggsd.prepare import (
    FUSION_PRESETS,
    FusionPreset,
    prepare_dataset,
    preset_for_dataset,
    resolve_preset,
)
from ggsd.synthetic.rooms import generate_indoor_scene

NAME = "room"
SIZE = (48, 64)  # (height, width) of the generated frames


def write_frames(scene_dir: Path, maps_dir: Path, synthetic: Any, depth_scale: float) -> None:
    """Four ScanNet-style RGB-D frames of the room, depth stored as ``depth_scale`` units/m."""
    from PIL import Image

    mesh = geom.MeshRaycaster(synthetic.mesh_vertices, synthetic.mesh_faces)
    k_full = scannet.SCANNET_DEPTH_INTRINSICS
    k = geom.scale_intrinsics(k_full, (480, 640), SIZE)
    for sub in ("color", "depth", "pose", "intrinsic"):
        (scene_dir / sub).mkdir(parents=True, exist_ok=True)
    maps_dir.mkdir(parents=True, exist_ok=True)
    intrinsic = np.eye(4)
    intrinsic[:3, :3] = k_full
    np.savetxt(scene_dir / "intrinsic" / "intrinsic_depth.txt", intrinsic)
    centre = synthetic.mesh_vertices.max(0) / 2
    rng = np.random.default_rng(5)
    for i in range(4):
        angle = np.pi * i / 2
        forward = np.array([np.cos(angle), np.sin(angle), -0.3])
        forward /= np.linalg.norm(forward)
        right = np.cross([0.0, 0.0, -1.0], forward)
        right /= np.linalg.norm(right)
        camera_to_world = np.eye(4)
        camera_to_world[:3, :3] = np.stack([right, np.cross(forward, right), forward], axis=1)
        camera_to_world[:3, 3] = [centre[0], centre[1], 1.4]
        depth = mesh.render_depth(k, geom.invert_pose(camera_to_world), SIZE).depth
        raw = np.round(np.nan_to_num(depth, posinf=0) * depth_scale).astype(np.uint16)
        Image.fromarray(raw).save(scene_dir / "depth" / f"{i}.png")
        Image.fromarray(np.zeros((*SIZE, 3), np.uint8)).save(scene_dir / "color" / f"{i}.png")
        np.savetxt(scene_dir / "pose" / f"{i}.txt", camera_to_world)
        np.save(maps_dir / f"{i}.npy", rng.normal(size=(4, 12, 16)).astype(np.float32))


def make_dataset(root: Path, dataset: str, depth_scale: float = 1000.0) -> tuple[Path, Path]:
    """One generated room in ``<root>/data/<dataset>_3d/train``; returns (frames, maps)."""
    synthetic = generate_indoor_scene(1, 3000)
    scene = synthetic.to_scene().replace(name=NAME)
    write_scene_3d(scene_3d_path(root / "data", dataset, "train", NAME), scene)
    frames, maps = root / "frames", root / "maps"
    write_frames(frames / NAME, maps / NAME, synthetic, depth_scale)
    return frames, maps


def cli_args(root: Path, dataset: str, frames: Path, maps: Path) -> list[str]:
    return [
        "prepare", str(root / "data"), "--dataset", dataset, "--splits", "train",
        "--superpoints", "none", "--frames", str(frames), "--features", str(maps),
        "--teacher", "toy", "--workers", "1", "--quiet",
    ]  # fmt: skip


def stored_features(root: Path, dataset: str) -> Any:
    return read_fused_features(features_path(root / "data", dataset, "toy", NAME, 0), 3000)


def record(root: Path, dataset: str) -> dict[str, Any]:
    folder = features_path(root / "data", dataset, "toy", NAME).parent
    return json.loads((folder / f"{NAME}.fusion.json").read_text())


def direct_fusion(root: Path, dataset: str, frames: Path, maps: Path, **settings: Any) -> Any:
    scene = read_scene_3d(scene_3d_path(root / "data", dataset, "train", NAME))
    step, depth_scale = settings.pop("frame_step"), settings.pop("depth_scale")
    return fusion.fuse_scene(
        scene.points,
        list(scannet.iter_frames(frames / NAME, every=step, depth_scale=depth_scale)),
        fusion.PrecomputedFeatures(maps / NAME),
        frame_step=1,
        **settings,
    )


def test_presets_match_design():
    # DESIGN.md "Fusion constants"; frame step / border of Matterport and nuScenes as OpenScene.
    assert FUSION_PRESETS["scannet"] == FusionPreset("scannet", 20, 1000.0, 0.25, 10, True)
    assert FUSION_PRESETS["scannet_paper"].relative_depth_tolerance == 0.2  # the supplement
    matterport = FUSION_PRESETS["matterport"]
    assert (matterport.depth_scale, matterport.relative_depth_tolerance) == (4000.0, 0.02)
    assert (matterport.frame_step, matterport.border, matterport.use_depth) == (1, 10, True)
    nuscenes = FUSION_PRESETS["nuscenes"]
    assert (nuscenes.use_depth, nuscenes.frame_step, nuscenes.border) == (False, 1, 5)
    assert preset_for_dataset("scannet") == "scannet"
    assert preset_for_dataset("matterport") == "matterport"
    assert preset_for_dataset("nuscenes") == "nuscenes"
    assert preset_for_dataset("custom") == preset_for_dataset("synthetic") == "scannet"
    resolved = resolve_preset("matterport", border=3, frame_step=None)
    assert resolved == FusionPreset("matterport", 1, 4000.0, 0.02, 3, True)
    assert resolve_preset("scannet", "scannet_paper").relative_depth_tolerance == 0.2


def test_cli_matterport_fuses_with_matterport_constants(tmp_path):
    # The bug: without --relative-depth-tolerance / --border the CLI fused every dataset with
    # ScanNet's 0.25·D, every 20th frame and millimetre depth.
    frames, maps = make_dataset(tmp_path, "matterport", depth_scale=4000.0)
    assert main(cli_args(tmp_path, "matterport", frames, maps)) == 0
    stored = stored_features(tmp_path, "matterport")
    expected = direct_fusion(
        tmp_path, "matterport", frames, maps, frame_step=1, depth_scale=4000.0,
        relative_depth_tolerance=0.02, border=10,
    )  # fmt: skip
    assert expected.num_views == 4
    np.testing.assert_array_equal(stored.feature_mask, expected.feature_mask)
    np.testing.assert_array_equal(stored.features, expected.features)
    scannet_like = direct_fusion(
        tmp_path, "matterport", frames, maps, frame_step=1, depth_scale=4000.0,
        relative_depth_tolerance=0.25, border=10,
    )  # fmt: skip
    # 0.25·D keeps occluded points too.
    assert scannet_like.feature_mask.sum() > stored.feature_mask.sum()
    assert record(tmp_path, "matterport") == {
        "name": "matterport",
        "frame_step": 1,
        "depth_scale": 4000.0,
        "relative_depth_tolerance": 0.02,
        "border": 10,
        "use_depth": True,
        "chunk_points": None,
        "chunk_splits": ["train"],
        "seed": 0,
    }


@pytest.fixture
def spy(monkeypatch):
    """Records the keyword arguments of every ``iter_frames`` and ``fuse_scene`` call."""
    calls: dict[str, list[dict[str, Any]]] = {"iter_frames": [], "fuse_scene": []}
    real_iter, real_fuse = scannet.iter_frames, fusion.fuse_scene

    def iter_frames(*args, **kwargs):
        calls["iter_frames"].append(kwargs)
        return real_iter(*args, **kwargs)

    def fuse_scene(points, frames, extractor, *args, **kwargs):
        frames = list(frames)
        calls["fuse_scene"].append({**kwargs, "depths": [f.depth is not None for f in frames]})
        return real_fuse(points, frames, extractor, *args, **kwargs)

    monkeypatch.setattr(scannet, "iter_frames", iter_frames)
    monkeypatch.setattr(fusion, "fuse_scene", fuse_scene)
    return calls


@pytest.mark.parametrize(
    ("flags", "where", "expected"),
    [
        ([], "iter_frames", {"every": 20, "depth_scale": 1000.0}),
        (["--frame-step", "2"], "iter_frames", {"every": 2}),
        (["--depth-scale", "4000"], "iter_frames", {"depth_scale": 4000.0}),
        (["--relative-depth-tolerance", "0.1"], "fuse_scene", {"relative_depth_tolerance": 0.1}),
        (["--border", "3"], "fuse_scene", {"border": 3}),
        (["--fusion-preset", "scannet_paper"], "fuse_scene", {"relative_depth_tolerance": 0.2}),
        ([], "fuse_scene", {"relative_depth_tolerance": 0.25, "border": 10, "depths": [True]}),
        (["--frame-step", "1", "--no-use-depth"], "fuse_scene", {"depths": [False] * 4}),
    ],
)
def test_each_flag_reaches_the_fusion_call(tmp_path, spy, flags, where, expected):
    frames, maps = make_dataset(tmp_path, "scannet")
    assert main([*cli_args(tmp_path, "scannet", frames, maps), *flags]) == 0
    (call,) = spy[where]
    assert {k: call[k] for k in expected} == expected


@pytest.mark.parametrize(
    ("flag", "value", "message"),
    [
        ("--relative-depth-tolerance", "-0.1", "relative_depth_tolerance must be finite and >= 0"),
        ("--relative-depth-tolerance", "nan", "relative_depth_tolerance must be finite"),
        ("--relative-depth-tolerance", "abc", "relative_depth_tolerance must be a number"),
        ("--border", "-1", "border must be an int >= 0"),
        ("--border", "abc", "border must be an int"),
        ("--border", "2.5", "border must be an int"),
        ("--frame-step", "0", "frame_step must be an int >= 1"),
        ("--depth-scale", "0", "depth_scale must be finite and > 0"),
        ("--fusion-preset", "kitti", "invalid choice"),
    ],
)
def test_bad_flag_values_name_the_flag(tmp_path, capsys, flag, value, message):
    with pytest.raises(SystemExit) as exit_info:
        main(["prepare", str(tmp_path), "--dataset", "scannet", flag, value])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {flag}" in err and message in err


def test_bad_values_in_the_python_api(tmp_path):
    frames, maps = make_dataset(tmp_path, "scannet")
    common = {"frames": frames, "features": maps, "teacher": "toy", "progress": False}
    bad = {
        "relative_depth_tolerance": -0.1,
        "border": -1,
        "frame_step": 0,
        "depth_scale": float("inf"),
        "use_depth": "no",
    }
    for key, value in bad.items():
        with pytest.raises(ConfigError, match=key):
            prepare_dataset(tmp_path / "data", "scannet", **common, **{key: value})
    with pytest.raises(ConfigError, match="fusion_preset must be one of"):
        prepare_dataset(tmp_path / "data", "scannet", **common, fusion_preset="kitti")


def test_resume_with_other_settings_refuses(tmp_path, capsys):
    frames, maps = make_dataset(tmp_path, "scannet")
    argv = [*cli_args(tmp_path, "scannet", frames, maps), "--frame-step", "1"]
    assert main(argv) == 0
    first = stored_features(tmp_path, "scannet")
    assert main(argv) == 0  # same settings: skipped
    assert "skipped" in capsys.readouterr().out
    assert main([*argv, "--relative-depth-tolerance", "0.02"]) == 1
    err = capsys.readouterr().err
    assert "relative_depth_tolerance=0.25 (asked: 0.02)" in err and "--overwrite" in err
    np.testing.assert_array_equal(
        stored_features(tmp_path, "scannet").feature_mask, first.feature_mask
    )
    # --overwrite recomputes with the new settings and records them.
    assert main([*argv, "--relative-depth-tolerance", "0.02", "--overwrite"]) == 0
    assert record(tmp_path, "scannet")["relative_depth_tolerance"] == 0.02
    assert stored_features(tmp_path, "scannet").feature_mask.sum() < first.feature_mask.sum()
    # Features without a record (an older ggsd, another tool) are not trusted either.
    folder = features_path(tmp_path / "data", "scannet", "toy", NAME).parent
    (folder / f"{NAME}.fusion.json").unlink()
    assert main([*argv, "--relative-depth-tolerance", "0.02"]) == 1
    assert "missing (fused features of unknown settings)" in capsys.readouterr().err


def test_resume_with_other_superpoint_parameters_refuses(tmp_path):
    make_dataset(tmp_path, "custom")
    root = tmp_path / "data"
    options = {"splits": "train", "workers": 1, "progress": False}
    assert prepare_dataset(root, "custom", voxel_size=0.05, **options).count("done") == 1
    assert prepare_dataset(root, "custom", voxel_size=0.05, **options).count("skipped") == 1
    with pytest.raises(ConfigError, match=r"voxel_size=0.05 \(asked: 0.1\)"):
        prepare_dataset(root, "custom", voxel_size=0.1, **options)
    summary = prepare_dataset(root, "custom", voxel_size=0.1, overwrite=True, **options)
    assert summary.count("done") == 1
    assert superpoints_path(root, "custom", NAME).is_file()


def test_cli_nuscenes_fuses_without_depth(tmp_path, spy):
    frames, maps = make_dataset(tmp_path, "nuscenes")
    assert main(cli_args(tmp_path, "nuscenes", frames, maps)) == 0
    (reading,), (call,) = spy["iter_frames"], spy["fuse_scene"]
    assert reading["every"] == 1
    assert call["border"] == 5 and call["depths"] == [False] * 4
    # No occlusion test: every point in front of a camera inside its image is kept.
    with_depth = direct_fusion(
        tmp_path, "nuscenes", frames, maps, frame_step=1, depth_scale=1000.0,
        relative_depth_tolerance=0.25, border=5,
    )  # fmt: skip
    assert stored_features(tmp_path, "nuscenes").feature_mask.sum() > with_depth.feature_mask.sum()
    assert record(tmp_path, "nuscenes")["use_depth"] is False


def test_stale_temporary_of_a_fusion_record_removed(tmp_path):
    frames, maps = make_dataset(tmp_path, "scannet")
    folder = features_path(tmp_path / "data", "scannet", "toy", NAME).parent
    folder.mkdir(parents=True)
    stale = folder / f".{NAME}.fusion.json.abc123_x.tmp"
    stale.write_text("{")
    assert main([*cli_args(tmp_path, "scannet", frames, maps), "--frame-step", "1"]) == 0
    assert not stale.exists()


def test_superpoint_defaults_come_from_geom():
    # One source for the paper's VCCS / outdoor parameters: geom.VCCS_DEFAULTS, OUTDOOR_DEFAULTS.
    from ggsd.cli import build_parser
    from ggsd.prepare import SuperpointOptions

    options = SuperpointOptions()
    assert options.vccs() == geom.VCCS_DEFAULTS
    outdoor = geom.OUTDOOR_DEFAULTS
    assert (options.plane_threshold, options.cluster_radius) == (
        outdoor.plane_threshold,
        outdoor.cluster_radius,
    )
    assert (options.ransac_iterations, options.ransac_seed) == (outdoor.iterations, outdoor.seed)
    changed = SuperpointOptions(seed_spacing=0.3, adjacency_radius=0.06).vccs()
    assert (changed.seed_spacing, changed.adjacency_radius, changed.w_color) == (0.3, 0.06, 0.2)
    args = build_parser().parse_args(["prepare", "x"])
    for key in ("voxel_size", "seed_spacing", "search_radius", "plane_threshold"):
        assert getattr(args, key) == getattr(options, key)
    assert (args.frame_step, args.depth_scale, args.border) == (None, None, None)
