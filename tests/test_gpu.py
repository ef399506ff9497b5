"""CUDA against CPU: every convolution type, the kernel maps, a MinkUNet18A training step under
AMP, the loader's pinned batches and a stage-1 + stage-2 run (``pytest -m gpu``; skipped where
no CUDA device exists)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from ggsd.builders import build_source
from ggsd.config import load_config
from ggsd.loader.batch import collate
from ggsd.loader.dataloader import make_loader
from ggsd.loader.dataset import DistillationDataset
from ggsd.loader.transforms import build_transforms
from ggsd.nn import MapKey, SparseConv3d, SparseConvTranspose3d, SparseTensor, build_backbone
from ggsd.train import engine
from tiny_dataset import make_tiny_dataset, tiny_overrides

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device"),
]

CUDA = torch.device("cuda")


@pytest.fixture(autouse=True)
def _exact_fp32():
    """TF32 off, so CPU and CUDA float32 products agree to float32 rounding."""
    previous = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    yield
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = previous


def _cloud(seed: int, n: int = 3000, batches: int = 2) -> SparseTensor:
    rng = np.random.default_rng(seed)
    points = [rng.uniform(0, 1.2, (n, 3)) for _ in range(batches)]
    features = [rng.normal(size=(n, 8)).astype(np.float32) for _ in range(batches)]
    return SparseTensor.from_points(points, features, voxel_size=0.04)


CONV_TYPES = [
    ("submanifold k3", dict(kernel_size=3)),
    ("submanifold k5", dict(kernel_size=5)),
    ("dilated k3 d2", dict(kernel_size=3, dilation=2)),
    ("strided k2 s2", dict(kernel_size=2, stride=2)),
    ("strided k3 s2", dict(kernel_size=3, stride=2)),
    ("linear k1", dict(kernel_size=1)),
]


@pytest.mark.parametrize("name,kwargs", CONV_TYPES, ids=[c[0] for c in CONV_TYPES])
def test_every_conv_type_matches_cpu(name: str, kwargs: dict) -> None:
    torch.manual_seed(0)
    conv = SparseConv3d(8, 16, **kwargs)
    x_cpu = _cloud(1)
    x_cpu.features.requires_grad_(True)
    out_cpu = conv(x_cpu)
    out_cpu.features.square().sum().backward()
    grad_w_cpu, grad_x_cpu = conv.weight.grad.clone(), x_cpu.features.grad.clone()

    conv_gpu = SparseConv3d(8, 16, **kwargs).to(CUDA)
    conv_gpu.load_state_dict(conv.state_dict())
    x_gpu = SparseTensor(x_cpu.features.detach().to(CUDA), x_cpu.coords.to(CUDA))
    assert x_gpu.context.uses_torch_maps()
    x_gpu.features.requires_grad_(True)
    out_gpu = conv_gpu(x_gpu)
    assert torch.equal(out_gpu.coords.cpu(), out_cpu.coords)
    torch.testing.assert_close(out_gpu.features.cpu(), out_cpu.features, rtol=1e-4, atol=1e-4)
    out_gpu.features.square().sum().backward()
    torch.testing.assert_close(conv_gpu.weight.grad.cpu(), grad_w_cpu, rtol=1e-3, atol=1e-3)
    torch.testing.assert_close(x_gpu.features.grad.cpu(), grad_x_cpu, rtol=1e-3, atol=1e-3)


def test_transposed_conv_matches_cpu() -> None:
    torch.manual_seed(0)
    down, up = SparseConv3d(8, 8, kernel_size=2, stride=2), SparseConvTranspose3d(8, 4)
    x_cpu = _cloud(2)
    out_cpu = up(down(x_cpu))
    down_gpu, up_gpu = down.to(CUDA), up.to(CUDA)
    x_gpu = SparseTensor(x_cpu.features.to(CUDA), x_cpu.coords.to(CUDA))
    out_gpu = up_gpu(down_gpu(x_gpu))
    torch.testing.assert_close(out_gpu.features.cpu(), out_cpu.features, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize(
    "key", [MapKey(1, 3), MapKey(1, 5), MapKey(1, 2, 2), MapKey(1, 3, 2), MapKey(1, 3, 1, 2)]
)
def test_device_maps_equal_the_rust_maps(key: MapKey) -> None:
    coords = _cloud(3).coords
    rust = SparseTensor(torch.zeros(len(coords), 1), coords).context
    rust.map_backend = "rust"
    device = SparseTensor(torch.zeros(len(coords), 1, device=CUDA), coords.to(CUDA)).context
    a, b = rust.kernel_map(key), device.kernel_map(key)
    assert a.volume == b.volume and a.num_pairs == b.num_pairs
    for k in range(a.volume):
        for rows_a, rows_b in zip(a.pairs(k), b.pairs(k)):
            assert torch.equal(rows_a.long(), rows_b.long().cpu())


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_minkunet18a_train_step_under_amp(dtype: torch.dtype) -> None:
    torch.manual_seed(0)
    model = build_backbone("MinkUNet18A", 1, 32).to(CUDA)
    x = _cloud(4, n=20000)
    x = SparseTensor(torch.ones(x.num_sites, 1, device=CUDA), x.coords.to(CUDA))
    reference = model(x).features.detach()
    scaler = torch.amp.GradScaler("cuda") if dtype == torch.float16 else None
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
    with torch.autocast("cuda", dtype=dtype):
        out = model(x).features
    assert out.dtype == dtype
    loss = out.float().square().mean()
    if scaler is None:
        loss.backward()
        optimizer.step()
    else:
        scaler.scale(loss).backward()
        scaler.step(optimizer)
        scaler.update()
    assert torch.isfinite(loss)
    for p in model.parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all()
    scale = reference.abs().max()
    got = out.detach().float() / scale
    torch.testing.assert_close(got, reference / scale, rtol=0.05, atol=0.05)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_tiny_dataset(tmp_path_factory.mktemp("tiny_gpu"))


def _config(tiny: Path, out: Path, *extra: str):
    overrides = [o for o in tiny_overrides(tiny, out) if not o.startswith("experiment.device")]
    return load_config(None, [*overrides, "experiment.device=cuda", "train.amp=true", *extra])


def test_loader_hands_out_pinned_batches_without_maps(tiny: Path, tmp_path: Path) -> None:
    config = _config(tiny, tmp_path / "run", "data.num_workers=2")
    model = build_backbone("MinkUNet14A", 1, 16)
    source = build_source(config, "train", superpoints=True)
    dataset = DistillationDataset(source, build_transforms(config.data.augment, train=True))
    loader = make_loader(
        dataset,
        batch_size=2,
        collate_fn=engine.collate_for(config, model, CUDA),
        shuffle=True,
        num_workers=2,
    )
    batch = next(iter(loader))
    assert not batch.input.context.maps  # built on the GPU, not in the workers
    assert batch.features_2d.is_pinned() and batch.input.features.is_pinned()
    assert batch.features_2d.dtype == torch.float16
    moved = engine.prepare_batch(batch, model.to(CUDA), CUDA)
    assert set(moved.input.context.maps) == set(model.kernel_map_keys())


@pytest.mark.parametrize("amp_dtype", ["bfloat16", "float16"])
def test_two_stage_run_on_cuda(tiny: Path, tmp_path: Path, amp_dtype: str) -> None:
    config = _config(tiny, tmp_path / "run", f"train.amp_dtype={amp_dtype}")
    result = engine.train(config, progress=False)
    history = result.history
    assert [h["stage"] for h in history] == [1.0, 1.0, 2.0]
    assert all(np.isfinite(h["loss"]) for h in history)
    assert history[1]["pixel"] < history[0]["pixel"]
    assert "self_distillation" in history[2]


def test_cuda_batch_forward_equals_cpu_batch_forward(tiny: Path, tmp_path: Path) -> None:
    config = _config(tiny, tmp_path / "run")
    source = build_source(config, "train", superpoints=True)
    scenes = [source.load(i, np.random.default_rng(i)) for i in range(2)]
    torch.manual_seed(0)
    model = build_backbone("MinkUNet14A", 1, 16).eval()
    cpu_batch = collate(scenes, voxel_size=0.05, map_keys=tuple(model.kernel_map_keys()))
    expected = model(cpu_batch.input).features
    gpu_model = model.to(CUDA)
    gpu_batch = engine.prepare_batch(collate(scenes, voxel_size=0.05), gpu_model, CUDA)
    got = gpu_model(gpu_batch.input).features.cpu()
    torch.testing.assert_close(got, expected.detach(), rtol=1e-3, atol=1e-3)
