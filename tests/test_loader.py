"""Lean training batches: float16 teacher features, int32 ids, no maps, pinning, transports."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from ggsd.data.scene import Scene
from ggsd.errors import DataError
from ggsd.loader.batch import DistillBatch, collate
from ggsd.loader.dataloader import PipeBatch, PipeDataLoader, make_loader, resolve_transport
from ggsd.loader.dataset import DistillationDataset
from ggsd.loader.transforms import Compose
from ggsd.nn import MapKey, build_backbone

VOXEL = 0.1


def make_scene(seed: int, n: int = 600, width: int = 8, name: str = "") -> Scene:
    rng = np.random.default_rng(seed)
    mask = rng.uniform(size=n) < 0.7
    sp = rng.integers(-1, 20, n)
    return Scene(
        points=rng.uniform(0, 1.2, (n, 3)).astype(np.float32),
        colors=rng.uniform(0, 1, (n, 3)).astype(np.float32),
        labels=rng.integers(0, 5, n),
        features=rng.normal(size=(int(mask.sum()), width)).astype(np.float16),
        feature_mask=mask,
        superpoint_ids=sp,
        name=name or f"scene{seed}",
    )


class Source:
    """A SceneSource of generated scenes (picklable for worker processes)."""

    def __init__(self, count: int, n: int = 600, width: int = 8) -> None:
        self.count, self.n, self.width = count, n, width

    def __len__(self) -> int:
        return self.count

    def load(self, index: int, rng=None) -> Scene:
        return make_scene(index, self.n, self.width)


def tensors(batch: DistillBatch) -> dict:
    """Every tensor a batch carries, by a stable name."""
    out = {
        "features_2d": batch.features_2d,
        "feature_mask": batch.feature_mask,
        "superpoint_ids": batch.superpoint_ids,
        "labels": batch.labels,
        "input": batch.input.features,
        "inverse": batch.input.context.inverse,
    }
    for stride, coords in batch.input.context.coords.items():
        out[f"coords{stride}"] = coords
    for key, kmap in batch.input.context.maps.items():
        out[f"{tuple(key)}.in"] = kmap.in_rows
        out[f"{tuple(key)}.out"] = kmap.out_rows
    return out


def assert_same_batch(a: DistillBatch, b: DistillBatch) -> None:
    ta, tb = tensors(a), tensors(b)
    assert ta.keys() == tb.keys()
    for name in ta:
        assert ta[name].dtype == tb[name].dtype and torch.equal(ta[name], tb[name]), name
    assert a.names == b.names and a.point_offsets == b.point_offsets
    assert {k: m.starts for k, m in a.input.context.maps.items()} == {
        k: m.starts for k, m in b.input.context.maps.items()
    }


def test_lean_dtypes_and_no_maps_by_default():
    scenes = [make_scene(0), make_scene(1)]
    batch = collate(scenes, voxel_size=VOXEL, input_kind="color")
    assert batch.features_2d.dtype == torch.float16
    assert batch.superpoint_ids.dtype == torch.int32
    assert batch.input.context.inverse.dtype == torch.int32
    assert batch.input.coords.dtype == torch.int32
    assert batch.feature_mask.dtype == torch.bool
    assert not batch.input.context.maps
    expected = np.concatenate([s.features for s in scenes])
    np.testing.assert_array_equal(batch.features_2d.numpy(), expected)
    ids = batch.superpoint_ids.numpy()
    assert len(np.unique(ids[: scenes[0].num_points])) + len(
        np.unique(ids[scenes[0].num_points :])
    ) == len(np.unique(ids))  # unique across scenes


def test_float32_features_that_overflow_float16_are_refused():
    scene = make_scene(0)
    big = Scene(
        points=scene.points,
        features=np.full(scene.features.shape, 1e6, np.float32),
        feature_mask=scene.feature_mask,
        name="huge",
    )
    with pytest.raises(DataError, match=r"huge .*float16"):
        collate([big], voxel_size=VOXEL)


def test_maps_built_on_the_device_give_the_same_forward():
    torch.manual_seed(0)
    model = build_backbone("MinkUNet14S", 3, 6).eval()
    scenes = [make_scene(2), make_scene(3)]
    keys = tuple(model.kernel_map_keys())
    shipped = collate(scenes, voxel_size=VOXEL, input_kind="color", map_keys=keys)
    assert set(shipped.input.context.maps) == set(keys)
    lean = collate(scenes, voxel_size=VOXEL, input_kind="color").to("cpu")
    assert not lean.input.context.maps
    lean.input.context.map_backend = "torch"  # what a CUDA device does by default
    lean.input.precompute(model)
    for key in keys:
        a, b = lean.input.context.maps[key], shipped.input.context.maps[key]
        assert a.starts == b.starts and torch.equal(a.in_rows, b.in_rows), key
    with torch.no_grad():
        want = model(shipped.input).to_points()
        got = model(lean.input).to_points()
    torch.testing.assert_close(got, want, rtol=0, atol=0)


def test_pin_memory_pins_every_tensor(monkeypatch):
    batch = collate([make_scene(4)], voxel_size=VOXEL, map_keys=(MapKey(1, 3), MapKey(1, 2, 2)))
    pinned_ids = set()

    def fake_pin(self, *args, **kwargs):
        copy = self.clone()
        pinned_ids.add(id(copy))
        return copy

    monkeypatch.setattr(torch.Tensor, "pin_memory", fake_pin)
    # What DataLoader(pin_memory=True)'s pin thread runs on each batch.
    pinned = torch.utils.data._utils.pin_memory.pin_memory(batch)
    assert isinstance(pinned, DistillBatch)
    for name, tensor in tensors(pinned).items():
        assert id(tensor) in pinned_ids, name
    assert_same_batch(pinned, batch)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="pinning needs CUDA")
def test_dataloader_hands_out_pinned_batches():
    dataset = DistillationDataset(Source(2), Compose(()))
    loader = make_loader(
        dataset,
        batch_size=2,
        collate_fn=lambda s: collate(s, voxel_size=VOXEL),
        shuffle=False,
        pin_memory=True,
    )
    batch = next(iter(loader))
    assert all(t.is_pinned() for t in tensors(batch).values())


def _collate_with_maps(scenes):
    return collate(
        scenes,
        voxel_size=VOXEL,
        input_kind="color",
        map_keys=(MapKey(1, 3), MapKey(1, 2, 2), MapKey(2, 2, 2, 1, True)),
    )


def test_pipe_and_shm_transports_give_equal_batches():
    dataset = DistillationDataset(Source(6), Compose(()), seed=3)
    runs = {}
    for transport in ("shm", "pipe"):
        loader = make_loader(
            dataset,
            batch_size=2,
            collate_fn=_collate_with_maps,
            shuffle=True,
            num_workers=2,
            transport=transport,
            pin_memory=False,
        )
        assert isinstance(loader, PipeDataLoader) == (transport == "pipe")
        runs[transport] = list(loader)
    assert len(runs["shm"]) == len(runs["pipe"]) == 3
    for a, b in zip(runs["shm"], runs["pipe"]):
        assert isinstance(b, DistillBatch)
        assert_same_batch(a, b)
        maps = b.input.context.maps
        assert maps[MapKey(2, 2, 2, 1, True)].in_rows is maps[MapKey(1, 2, 2)].out_rows


def test_pipe_batch_round_trip_and_pin():
    batch = _collate_with_maps([make_scene(5)])
    packed = PipeBatch(batch)
    assert isinstance(packed.payload, bytes)
    assert_same_batch(packed.unpack(), batch)
    if torch.cuda.is_available():
        assert all(t.is_pinned() for t in tensors(packed.pin_memory()).values())


def test_resolve_transport(tmp_path: Path):
    free = shutil.disk_usage(tmp_path).free
    assert resolve_transport("auto", num_workers=2, batch_bytes=1, shm_path=str(tmp_path)) == "shm"
    assert (
        resolve_transport("auto", num_workers=2, batch_bytes=free, shm_path=str(tmp_path)) == "pipe"
    )
    assert resolve_transport("auto", num_workers=2, shm_path=str(tmp_path / "missing")) == "pipe"
    assert resolve_transport("pipe", num_workers=0) == "shm"  # no workers, no transport
    assert resolve_transport("shm", num_workers=1) == "shm"
    with pytest.raises(ValueError, match="transport"):
        resolve_transport("tcp", num_workers=1)
    with pytest.raises(ValueError, match="batch_bytes"):
        resolve_transport("auto", num_workers=1, batch_bytes=-1)


SMALL_SHM_SCRIPT = textwrap.dedent(
    """
    import sys
    sys.path.insert(0, {tests!r})
    from test_loader import Source, VOXEL
    from ggsd.loader.batch import collate
    from ggsd.loader.dataloader import make_loader
    from ggsd.loader.dataset import DistillationDataset
    from ggsd.loader.transforms import Compose
    import functools

    # Two scenes of 40k points x 512 float16 features: a 2 x 28 MB batch, over a 64 MB /dev/shm
    # with the prefetched second batch.
    dataset = DistillationDataset(Source(4, n=40000, width=512), Compose(()))
    collate_fn = functools.partial(collate, voxel_size=VOXEL)
    for transport in ("shm", "pipe"):
        loader = make_loader(dataset, batch_size=2, collate_fn=collate_fn, shuffle=False,
                             num_workers=1, transport=transport, pin_memory=False,
                             timeout=30)
        try:
            sizes = [b.features_2d.shape[0] for b in loader]
            print(transport, "ok", sizes, flush=True)
        except Exception as err:
            print(transport, "failed", type(err).__name__, flush=True)
    """
)


@pytest.mark.slow
@pytest.mark.skipif(
    shutil.which("unshare") is None or not hasattr(os, "geteuid") or os.geteuid() != 0,
    reason="needs unshare and root to mount a small /dev/shm",
)
def test_pipe_transport_works_with_a_64mb_dev_shm():
    script = SMALL_SHM_SCRIPT.format(tests=str(Path(__file__).parent))
    command = (
        "mount -t tmpfs -o size=64m tmpfs /dev/shm || exit 77; "
        f"exec {sys.executable} -c {_quote(script)}"
    )
    result = subprocess.run(
        ["unshare", "-m", "--propagation", "private", "sh", "-c", command],
        capture_output=True,
        text=True,
        timeout=240,
    )
    if result.returncode == 77:
        pytest.skip(f"cannot mount a tmpfs here: {result.stderr.strip()}")
    lines = result.stdout.splitlines()
    assert any(line.startswith("shm failed") for line in lines), result.stdout + result.stderr
    assert any(line.startswith("pipe ok") for line in lines), result.stdout + result.stderr


def _quote(text: str) -> str:
    return "'" + text.replace("'", "'\"'\"'") + "'"
