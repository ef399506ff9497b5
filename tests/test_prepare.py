"""``ggsd prepare`` on generated (SYNTHETIC) scenes: outputs, shards, resume, fusion, errors."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ggsd import fusion, geom
from ggsd.cli import main
from ggsd.data import scannet
from ggsd.data.openscene import (
    features_path,
    fused_feature_paths,
    read_fused_features,
    read_scene_3d,
    read_superpoints,
    scene_3d_path,
    superpoints_path,
    write_scene_3d,
)
from ggsd.errors import ConfigError, DataError
from ggsd.prepare import (
    dataset_tasks,
    parse_shard,
    prepare_dataset,
    prepare_scene,
    shard_tasks,
)
from ggsd.synthetic.lidar import LidarSpec
from ggsd.synthetic.rooms import generate_indoor_scene
from ggsd.synthetic.streets import generate_outdoor_scene

DATASET = "synthetic"


def make_dataset(
    root: Path, count: int = 6, points: int = 3000, outdoor: bool = False, seed: int = 0
) -> list[str]:
    """Writes ``count`` generated scenes (2/3 train, 1/3 val); returns their names."""
    names = []
    for i in range(count):
        if outdoor:  # a LiDAR sweep of about `points` returns
            lidar = LidarSpec(azimuth_steps=points // 30)
            synthetic = generate_outdoor_scene(seed + i, lidar=lidar)
        else:
            synthetic = generate_indoor_scene(seed + i, points)
        scene = synthetic.to_scene().replace(name=f"scene{i:03d}")
        split = "val" if i % 3 == 2 else "train"
        write_scene_3d(scene_3d_path(root, DATASET, split, scene.name), scene)
        names.append(scene.name)
    return names


def temporaries(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if p.name.endswith(".tmp")]


@pytest.fixture(scope="module")
def indoor(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[str]]:
    root = tmp_path_factory.mktemp("indoor")
    return root, make_dataset(root)


def test_outputs_match_vccs_run_directly(indoor, tmp_path):
    root, names = indoor
    params = {"voxel_size": 0.05, "seed_spacing": 0.4}
    summary = prepare_dataset(root, DATASET, output=tmp_path, workers=2, progress=False, **params)
    assert summary.count("done") == len(names) and not summary.failed
    for result in summary.scenes:
        scene = read_scene_3d(scene_3d_path(root, DATASET, result.split, result.name))
        stored = read_superpoints(superpoints_path(tmp_path, DATASET, result.name), 3000)
        direct = geom.supervoxels(scene.points, scene.colors, **params)
        np.testing.assert_array_equal(stored.superpoint_ids, direct.superpoint_ids)
        assert stored.params["method"] == "vccs"
        assert stored.params["voxel_size"] == 0.05 and stored.params["seed_spacing"] == 0.4
        assert result.num_superpoints == direct.num_superpoints and result.num_points == 3000
    table = summary.table()
    rows = {line[:32].strip(): line[32:].strip() for line in table.splitlines()}
    assert rows["done"] == str(len(names)) and rows["skipped"] == "0"
    assert "superpoints (mean / min / max)" in table
    assert not temporaries(tmp_path)
    # In-process and 2 workers agree (results do not depend on the process layout).
    again = prepare_dataset(
        root, DATASET, output=tmp_path / "one", workers=1, progress=False, **params
    )
    for name in names:
        np.testing.assert_array_equal(
            read_superpoints(superpoints_path(tmp_path / "one", DATASET, name)).superpoint_ids,
            read_superpoints(superpoints_path(tmp_path, DATASET, name)).superpoint_ids,
        )
    assert again.count("done") == len(names)


def test_outdoor_recipe(tmp_path):
    names = make_dataset(tmp_path, count=3, points=4000, outdoor=True)
    summary = prepare_dataset(
        tmp_path, DATASET, superpoints="outdoor", workers=1, progress=False, ransac_seed=3
    )
    assert summary.count("done") == 3
    for result in summary.scenes:
        scene = read_scene_3d(scene_3d_path(tmp_path, DATASET, result.split, result.name))
        stored = read_superpoints(superpoints_path(tmp_path, DATASET, result.name))
        direct = geom.outdoor_superpoints(scene.points, seed=3)
        np.testing.assert_array_equal(stored.superpoint_ids, direct)
        assert stored.params == {
            "method": "outdoor",
            "plane_threshold": 0.2,
            "cluster_radius": 0.2,
            "iterations": 1000,
            "seed": 3,
        }
    assert sorted(r.name for r in summary.scenes) == names


def test_shards_partition_the_scenes(indoor, tmp_path):
    root, names = indoor
    tasks = dataset_tasks(root, DATASET, ("train", "val"))
    assert [t.name for t in tasks] == sorted(names)
    for n in (1, 2, 3, 4, 7):
        parts = [shard_tasks(tasks, (i, n)) for i in range(n)]
        flat = [t.name for part in parts for t in part]
        assert sorted(flat) == sorted(names) and len(flat) == len(set(flat))
    # Two machines, each its shard, into one output: every scene exactly once.
    done = []
    for i in range(2):
        summary = prepare_dataset(
            root, DATASET, output=tmp_path, shard=f"{i}/2", workers=1, progress=False
        )
        assert summary.shard == (i, 2)
        done += [r.name for r in summary.scenes if r.status == "done"]
    assert sorted(done) == sorted(names)
    assert sorted(p.stem for p in (tmp_path / f"{DATASET}_superpoints").iterdir()) == names


def test_skips_finished_scenes_and_overwrite(indoor, tmp_path):
    root, names = indoor
    prepare_dataset(root, DATASET, output=tmp_path, splits="train", workers=1, progress=False)
    train = [r.name for r in dataset_tasks(root, DATASET, "train")]
    mtimes = {n: superpoints_path(tmp_path, DATASET, n).stat().st_mtime_ns for n in train}
    # A truncated file is not "done": it is recomputed.
    broken = superpoints_path(tmp_path, DATASET, train[0])
    broken.write_bytes(broken.read_bytes()[:20])
    summary = prepare_dataset(root, DATASET, output=tmp_path, workers=1, progress=False)
    status = {r.name: r.status for r in summary.scenes}
    assert status[train[0]] == "done"
    assert all(status[n] == "skipped" for n in train[1:])
    assert all(status[n] == "done" for n in names if n not in train)
    for n in train[1:]:
        assert superpoints_path(tmp_path, DATASET, n).stat().st_mtime_ns == mtimes[n]
    read_superpoints(broken, 3000)
    again = prepare_dataset(
        root, DATASET, output=tmp_path, workers=1, progress=False, overwrite=True
    )
    assert again.count("done") == len(names)


def test_resume_after_sigkill(tmp_path):
    root = tmp_path / "data"
    names = make_dataset(root, count=8, points=20000)
    command = [sys.executable, "-m", "ggsd", "prepare", str(root), "--dataset", DATASET]
    command += ["--workers", "1", "--quiet"]
    out_dir = root / f"{DATASET}_superpoints"
    env = {**os.environ, "GGSD_NUM_THREADS": "1"}
    proc = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while not (out_dir.is_dir() and any(p.suffix == ".pt" for p in out_dir.iterdir())):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no output within 120 s"
            time.sleep(0.01)
        time.sleep(0.3)  # well inside a later scene
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
        proc.stdout.close()  # type: ignore[union-attr]
        proc.stderr.close()  # type: ignore[union-attr]
    finished = {p.stem: p.stat().st_mtime_ns for p in out_dir.glob("*.pt")}
    assert 1 <= len(finished) < len(names), "kill landed outside the run"
    for name in finished:  # every file a killed run left is complete
        read_superpoints(out_dir / f"{name}.pt", 20000)
    rerun = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr
    for name, mtime in finished.items():
        assert (out_dir / f"{name}.pt").stat().st_mtime_ns == mtime, name
    assert sorted(p.stem for p in out_dir.glob("*.pt")) == names
    assert not temporaries(root)
    skipped = [line for line in rerun.stdout.splitlines() if line.strip().startswith("skipped")]
    assert skipped and int(skipped[0].split()[-1]) == len(finished)


def test_stale_temporaries_of_own_scenes_removed(indoor, tmp_path):
    root, names = indoor
    folder = tmp_path / f"{DATASET}_superpoints"
    folder.mkdir(parents=True)
    mine = folder / f".{names[0]}.pt.abc123_x.tmp"
    other = folder / ".someone_else.pt.abc123_x.tmp"
    mine.write_bytes(b"partial")
    other.write_bytes(b"partial")
    prepare_dataset(root, DATASET, output=tmp_path, shard="0/2", workers=1, progress=False)
    assert not mine.exists() and other.exists()


def test_single_ply(tmp_path):
    synthetic = generate_indoor_scene(7, 3000)
    ply = tmp_path / "my_room.ply"
    _write_ply(ply, synthetic.points, synthetic.colors)
    out = tmp_path / "out"
    result = prepare_scene(ply, out, voxel_size=0.05)
    assert result.status == "done" and result.name == "my_room" and result.num_points == 3000
    scene = read_scene_3d(scene_3d_path(out, "custom", "train", "my_room"))
    np.testing.assert_allclose(scene.points, synthetic.points, atol=1e-6)
    np.testing.assert_allclose(scene.colors, np.round(synthetic.colors * 255) / 255, atol=1e-6)
    direct = geom.vccs(scene.points, scene.colors, voxel_size=0.05)
    stored = read_superpoints(superpoints_path(out, "custom", "my_room"), 3000)
    np.testing.assert_array_equal(stored.superpoint_ids, direct)
    assert prepare_scene(ply, out, voxel_size=0.05).status == "skipped"
    # The CLI on the same file: the output is a dataset the loader reads.
    assert main(["prepare", str(ply), "--output", str(tmp_path / "cli"), "--quiet"]) == 0
    assert superpoints_path(tmp_path / "cli", "custom", "my_room").is_file()


def test_folder_of_scans_becomes_a_dataset(tmp_path):
    from ggsd.data import OpenSceneDataset

    scans = tmp_path / "scans"
    scans.mkdir()
    for i in range(3):
        synthetic = generate_indoor_scene(10 + i, 2000)
        _write_ply(scans / f"room{i}.ply", synthetic.points, synthetic.colors)
    out = tmp_path / "out"
    # One worker: in-process (the worker processes are test_outputs_match_vccs_run_directly's).
    argv = ["prepare", str(scans), "--output", str(out), "--quiet", "--voxel-size", "0.05"]
    argv += ["--workers", "1"]
    assert main(argv) == 0
    loaded = OpenSceneDataset(out, "custom", "train", superpoints=True)
    assert loaded.names == ["room0", "room1", "room2"]
    for scene in loaded:
        direct = geom.vccs(scene.points, scene.colors, voxel_size=0.05)
        np.testing.assert_array_equal(scene.superpoint_ids, direct)
    mtimes = [p.stat().st_mtime_ns for p in sorted((out / "custom_superpoints").iterdir())]
    assert main(argv) == 0  # resumable: nothing recomputed
    assert mtimes == [p.stat().st_mtime_ns for p in sorted((out / "custom_superpoints").iterdir())]


def _write_ply(path: Path, points: np.ndarray, colors: np.ndarray) -> None:
    from plyfile import PlyData, PlyElement

    vertex = np.empty(
        len(points),
        dtype=[(k, "f4") for k in "xyz"] + [(k, "u1") for k in ("red", "green", "blue")],
    )
    for i, k in enumerate("xyz"):
        vertex[k] = points[:, i]
    rgb = np.round(colors * 255).astype(np.uint8)
    for i, k in enumerate(("red", "green", "blue")):
        vertex[k] = rgb[:, i]
    PlyData([PlyElement.describe(vertex, "vertex")]).write(str(path))


def _write_frames(scene_dir: Path, feature_dir: Path, synthetic, rng, count: int = 4) -> None:
    """ScanNet-style frames of the generated room (depth rendered from its mesh) + feature maps."""
    from PIL import Image

    mesh = geom.MeshRaycaster(synthetic.mesh_vertices, synthetic.mesh_faces)
    size = (48, 64)
    k_full = scannet.SCANNET_DEPTH_INTRINSICS
    k = geom.scale_intrinsics(k_full, (480, 640), size)
    for sub in ("color", "depth", "pose", "intrinsic"):
        (scene_dir / sub).mkdir(parents=True, exist_ok=True)
    feature_dir.mkdir(parents=True, exist_ok=True)
    intrinsic = np.eye(4)
    intrinsic[:3, :3] = k_full
    np.savetxt(scene_dir / "intrinsic" / "intrinsic_depth.txt", intrinsic)
    centre = synthetic.mesh_vertices.max(0) / 2
    for i in range(count):
        angle = 2 * np.pi * i / count
        forward = np.array([np.cos(angle), np.sin(angle), -0.3])
        forward /= np.linalg.norm(forward)
        right = np.cross([0.0, 0.0, -1.0], forward)
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        camera_to_world = np.eye(4)
        camera_to_world[:3, :3] = np.stack([right, down, forward], axis=1)
        camera_to_world[:3, 3] = [centre[0], centre[1], 1.4]
        depth = mesh.render_depth(k, geom.invert_pose(camera_to_world), size).depth
        depth_mm = np.round(np.nan_to_num(depth, posinf=0) * 1000).astype(np.uint16)
        Image.fromarray(depth_mm).save(scene_dir / "depth" / f"{i}.png")
        Image.fromarray(np.zeros((*size, 3), np.uint8)).save(scene_dir / "color" / f"{i}.png")
        np.savetxt(scene_dir / "pose" / f"{i}.txt", camera_to_world)
        np.save(feature_dir / f"{i}.npy", rng.normal(size=(4, 12, 16)).astype(np.float32))


def test_fusion_and_chunks_match_fuse_scene(tmp_path, rng):
    root, frames_root, maps_root = tmp_path / "data", tmp_path / "frames", tmp_path / "maps"
    synthetics = {}
    for i in range(2):
        synthetic = generate_indoor_scene(i, 4000)
        name = f"scene{i:03d}"
        write_scene_3d(
            scene_3d_path(root, DATASET, "train", name), synthetic.to_scene().replace(name=name)
        )
        _write_frames(frames_root / name, maps_root / name, synthetic, rng)
        synthetics[name] = synthetic
    settings = {
        "splits": "train",
        "superpoints": "none",
        "frames": frames_root,
        "features": maps_root,
        "teacher": "toy",
        "frame_step": 1,
        "chunk_points": 300,
        "progress": False,
    }
    summary = prepare_dataset(root, DATASET, workers=2, **settings)
    assert summary.count("done") == 2, summary.table()
    for result in summary.scenes:
        scene = read_scene_3d(scene_3d_path(root, DATASET, "train", result.name))
        direct = fusion.fuse_scene(
            scene.points,
            list(scannet.iter_frames(frames_root / result.name, every=1)),
            fusion.PrecomputedFeatures(maps_root / result.name),
            frame_step=1,
        )
        assert direct.num_views == 4 and result.num_views == 4
        seen = int(direct.feature_mask.sum())
        assert seen > 300
        paths = fused_feature_paths(features_path(root, DATASET, "toy", "x").parent, result.name)
        assert len(paths) == result.num_feature_files == int(np.ceil(seen / 300))
        union = np.zeros(scene.num_points, bool)
        dense = direct.dense(np.nan)
        for path in paths:
            chunk = read_fused_features(path, scene.num_points)
            assert not (union & chunk.feature_mask).any()  # chunks are disjoint
            union |= chunk.feature_mask
            # Equal shares of the seen points, at most chunk_points each.
            assert int(chunk.feature_mask.sum()) in (seen // len(paths), -(-seen // len(paths)))
            np.testing.assert_array_equal(chunk.features, dense[chunk.feature_mask])
        np.testing.assert_array_equal(union, direct.feature_mask)
    # Resumable too: a second run skips both scenes.
    again = prepare_dataset(root, DATASET, workers=1, **settings)
    assert again.count("skipped") == 2


def test_bad_inputs(indoor, tmp_path, capsys):
    root, _ = indoor
    with pytest.raises(DataError, match=r"root.*no such folder"):
        prepare_dataset(tmp_path / "missing", DATASET, progress=False)
    with pytest.raises(DataError, match="synthetic_3d/test"):
        prepare_dataset(root, DATASET, splits="test", progress=False)
    for text in ("1/1", "3", "a/b", "-1/2", "0/0", "1/2/3"):
        with pytest.raises(ConfigError, match="shard"):
            parse_shard(text)
    with pytest.raises(ConfigError, match="superpoints must be"):
        prepare_dataset(root, DATASET, superpoints="slic", progress=False)
    with pytest.raises(ConfigError, match=r"unknown options.*voxel"):
        prepare_dataset(root, DATASET, voxelsize=0.02, progress=False)
    with pytest.raises(ConfigError, match="exactly one of extractor and features"):
        prepare_dataset(root, DATASET, frames=tmp_path, teacher="t", progress=False)
    frames = tmp_path / "frames"
    frames.mkdir()
    unpicklable = fusion.ImageFeatureExtractor(lambda color: color, channels=3)
    with pytest.raises(ConfigError, match="extractor must be picklable"):
        prepare_dataset(
            root,
            DATASET,
            output=tmp_path,
            frames=frames,
            extractor=unpicklable,
            teacher="t",
            workers=2,
            progress=False,
        )
    with pytest.raises(ConfigError, match="workers"):
        prepare_dataset(root, DATASET, output=tmp_path, workers=0, progress=False)
    assert main(["prepare", str(tmp_path / "missing"), "--dataset", DATASET]) == 1
    assert "no such file or folder" in capsys.readouterr().err
    assert main(["prepare", str(root), "--dataset", DATASET, "--shard", "2/2"]) == 1
    assert "shard" in capsys.readouterr().err
    assert main(["prepare", str(root), "--dataset", "scannet", "--output", str(tmp_path)]) == 1
    assert "--dataset" in capsys.readouterr().err


def test_scaled_intrinsics_and_frame_pose():
    k = scannet.scale_intrinsics(scannet.SCANNET_DEPTH_INTRINSICS, (480, 640), (240, 320))
    np.testing.assert_allclose(k[:2, 2], [159.5, 119.5])  # pixel centres stay aligned
    np.testing.assert_allclose(k[0, 0], 577.870605 / 2)
    # Scaling there and back is the identity.
    back = geom.scale_intrinsics(k, (240, 320), (480, 640))
    np.testing.assert_allclose(back, scannet.SCANNET_DEPTH_INTRINSICS, rtol=1e-12)
    pose = np.eye(4)
    pose[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]  # 90° about z
    pose[:3, 3] = [1.0, 2.0, 3.0]
    frame = fusion.Frame("0", None, np.zeros((4, 5), np.float32), pose, np.eye(3))
    assert frame.image_size == (4, 5)
    np.testing.assert_allclose(frame.world_to_camera @ pose, np.eye(4), atol=1e-12)


@pytest.mark.slow
def test_hundred_scenes(tmp_path):
    names = make_dataset(tmp_path, count=100, points=20000)
    start = time.perf_counter()
    summary = prepare_dataset(tmp_path, DATASET, progress=False)
    seconds = time.perf_counter() - start
    assert summary.count("done") == 100 and not summary.failed
    print(f"\n{summary.table()}\n100 scenes × 20k points: {seconds:.1f} s")
    assert sorted(p.stem for p in (tmp_path / f"{DATASET}_superpoints").iterdir()) == names


def test_extractor_given_as_module_factory(tmp_path, rng, monkeypatch):
    (tmp_path / "my_teacher.py").write_text(
        "import numpy as np\n"
        "from ggsd.fusion import ImageFeatureExtractor\n"
        "def make():\n"
        "    return ImageFeatureExtractor(\n"
        "        lambda color: np.full((3, 6, 8), color.shape[1], np.float32), channels=3)\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    root, frames = tmp_path / "data", tmp_path / "frames"
    synthetic = generate_indoor_scene(3, 3000)
    write_scene_3d(scene_3d_path(root, DATASET, "val", "room"), synthetic.to_scene())
    _write_frames(frames / "room", tmp_path / "unused", synthetic, rng, count=2)
    argv = ["prepare", str(root), "--dataset", DATASET, "--superpoints", "none", "--quiet"]
    argv += ["--frames", str(frames), "--extractor", "my_teacher:make", "--teacher", "mine"]
    argv += ["--splits", "val", "--frame-step", "1", "--workers", "1"]
    assert main(argv) == 0
    stored = read_fused_features(features_path(root, DATASET, "mine", "room", 0), 3000)
    assert stored.feature_mask.sum() > 100
    np.testing.assert_array_equal(stored.features, 64)  # the colour width, as the model says
    # Done scenes are skipped before any extractor is imported.
    assert main([*argv, "--extractor", "not_imported:make"]) == 0
    assert main([*argv, "--extractor", "nomodule"]) == 1
