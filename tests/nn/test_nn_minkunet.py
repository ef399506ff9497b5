"""MinkUNet: MinkowskiEngine parameter counts, per-point outputs, learning, bad inputs."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch

from ggsd.errors import ConfigError, GeomError, ShapeError
from ggsd.nn import CONFIGS, MinkUNet, SparseTensor, build_backbone
from ggsd.synthetic.rooms import box_room_cloud


def count_parameters(in_channels, out_channels, layers, planes, init=32, head_bias=True):
    """MinkowskiEngine's MinkUNetBase, counted from its config (kernel volume × in × out)."""

    def conv(k, cin, cout):
        return k**3 * cin * cout

    def bn(c):
        return 2 * c

    def block(cin, cout):
        n = conv(3, cin, cout) + bn(cout) + conv(3, cout, cout) + bn(cout)
        return n + (conv(1, cin, cout) + bn(cout) if cin != cout else 0)

    def stage(cin, cout, blocks):
        return block(cin, cout) + (blocks - 1) * block(cout, cout)

    total = conv(5, in_channels, init) + bn(init)
    width = init
    for i in range(4):
        total += conv(2, width, width) + bn(width) + stage(width, planes[i], layers[i])
        width = planes[i]
    skips = (planes[2], planes[1], planes[0], init)
    for j in range(4):
        total += conv(2, width, planes[4 + j]) + bn(planes[4 + j])
        total += stage(planes[4 + j] + skips[j], planes[4 + j], layers[4 + j])
        width = planes[4 + j]
    return total + conv(1, width, out_channels) + (out_channels if head_bias else 0)


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_parameter_count_matches_minkowski_config(name):
    config = CONFIGS[name]
    model = build_backbone(name, 3, 20)
    got = sum(p.numel() for p in model.parameters())
    assert got == count_parameters(3, 20, config.layers, config.planes, init=config.init_dim)


def test_minkunet18a_parameter_count_written_down():
    # MinkowskiEngine MinkUNet18A, RGB in: 20 classes (its ScanNet example) and 512 (LSeg).
    assert count_parameters(3, 20, (2,) * 8, (32, 64, 128, 256, 128, 128, 96, 96)) == 15_493_172
    model = build_backbone("MinkUNet18A", 3, 512)
    assert sum(p.numel() for p in model.parameters()) == 15_540_896


def test_names_follow_minkowski_engine():
    names = dict(build_backbone("MinkUNet14A", 3, 8).named_parameters())
    assert names["conv0p1s1.weight"].shape == (125, 3, 32)
    assert names["conv1p1s2.weight"].shape == (8, 32, 32)
    assert names["convtr4p16s2.weight"].shape == (8, 256, 128)
    assert names["block5.0.downsample.0.weight"].shape == (1, 256, 128)
    assert names["final.weight"].shape == (1, 96, 8) and "final.bias" in names


def test_unknown_backbone():
    with pytest.raises(ConfigError, match="MinkUNet18A"):
        build_backbone("MinkUNet99", 3, 8)


def test_forward_two_scenes_and_learning():
    torch.manual_seed(0)
    # Two box rooms at about one point per 3 × 3 cm of surface.
    rooms = [box_room_cloud(15_000, size=(2.0, 1.6, 1.2), seed=1)]
    rooms.append(box_room_cloud(8_500, size=(1.4, 1.2, 1.0), seed=2))
    points = [room.points for room in rooms]
    colors = [room.colors / np.float32(255) for room in rooms]
    st = SparseTensor.from_points(points, colors, voxel_size=0.05)
    sizes = [len(p) for p in points]
    assert st.point_offsets == (0, sizes[0], sizes[0] + sizes[1])
    model = build_backbone("MinkUNet18A", 3, 16)
    st.precompute(model)
    built = len(st.context.maps)
    st = pickle.loads(pickle.dumps(st))  # as from a DataLoader worker
    out = model(st)
    assert len(st.context.maps) == built  # everything was precomputed
    per_point = out.to_points()
    assert per_point.shape == (sum(sizes), 16)
    assert torch.equal(per_point, st.point_features(out))
    # Points of one voxel share the voxel's output.
    inverse = st.context.inverse
    torch.testing.assert_close(per_point, out.features[inverse])

    target = torch.randn(sum(sizes), 16, generator=torch.Generator().manual_seed(3))
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(6):
        optimizer.zero_grad()
        loss = torch.nn.functional.mse_loss(model(st).to_points(), target)
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < 0.9 * losses[0], losses


def test_mean_and_first_reduction():
    points = np.array([[0.01, 0.01, 0.01], [0.02, 0.03, 0.01], [0.5, 0.5, 0.5]])
    features = np.array([[1.0], [3.0], [5.0]])
    mean = SparseTensor.from_points(points, features, voxel_size=0.1)
    first = SparseTensor.from_points(points, features, voxel_size=0.1, reduce="first")
    assert mean.features[:, 0].tolist() == [2.0, 5.0]
    assert first.features[:, 0].tolist() == [1.0, 5.0]
    ones = SparseTensor.from_points(points, voxel_size=0.1)
    assert ones.features.tolist() == [[1.0], [1.0]]


def test_points_and_batch_equal_list():
    rng = np.random.default_rng(0)
    a, b = rng.uniform(0, 1, (300, 3)), rng.uniform(0, 1, (200, 3))
    fa, fb = rng.normal(size=(300, 2)), rng.normal(size=(200, 2))
    listed = SparseTensor.from_points([a, b], [fa, fb], voxel_size=0.1)
    batched = SparseTensor.from_points(
        np.concatenate([a, b]),
        np.concatenate([fa, fb]),
        voxel_size=0.1,
        batch=np.repeat([0, 1], [300, 200]),
    )
    assert torch.equal(listed.coords, batched.coords)
    torch.testing.assert_close(listed.features, batched.features)
    assert listed.voxel_offsets[0] == 0 and listed.voxel_offsets[-1] == listed.num_sites


def test_to_device(device):
    room = box_room_cloud(5_000, size=(1.0, 1.0, 0.8), seed=5)
    points, colors = room.points, room.colors / np.float32(255)
    model = build_backbone("MinkUNet14A", 3, 4).eval()
    st = SparseTensor.from_points([points], [colors], voxel_size=0.05).precompute(model)
    with torch.no_grad():
        expected = model(st).to_points()
        moved = st.to(device, non_blocking=True)
        assert moved.context is not st.context and moved.coords.device.type == device
        got = model.to(device)(moved).to_points()
    torch.testing.assert_close(got.cpu(), expected, rtol=1e-3, atol=1e-3)


class TestBadInputs:
    def test_float_coordinates(self):
        with pytest.raises(TypeError, match="coords must be an integer"):
            SparseTensor(torch.zeros(2, 3), np.zeros((2, 4), np.float32))
        with pytest.raises(TypeError, match="coords must be an integer"):
            SparseTensor(torch.zeros(2, 3), torch.zeros(2, 4))

    def test_coordinate_shape(self):
        with pytest.raises(ShapeError, match=r"coords must have shape \(N, 4\)"):
            SparseTensor(torch.zeros(2, 3), np.zeros((2, 3), np.int32))

    def test_empty(self):
        with pytest.raises(GeomError, match="coords is empty"):
            SparseTensor(torch.zeros(0, 3), np.zeros((0, 4), np.int32))
        with pytest.raises(GeomError, match="points is empty"):
            SparseTensor.from_points(np.zeros((0, 3)), voxel_size=0.1)
        with pytest.raises(GeomError, match="empty list"):
            SparseTensor.from_points([], voxel_size=0.1)

    def test_feature_length_mismatch(self):
        coords = np.array([[0, 0, 0, 0], [0, 1, 0, 0]], np.int32)
        with pytest.raises(ShapeError, match="features has 3 rows but the coordinates have 2"):
            SparseTensor(torch.zeros(3, 3), coords)
        with pytest.raises(ShapeError, match="features has 4 rows"):
            SparseTensor.from_points(np.zeros((5, 3)), np.zeros((4, 2)), voxel_size=0.1)

    def test_mismatched_batch_sizes(self):
        points = [np.zeros((5, 3)), np.ones((4, 3))]
        with pytest.raises(ShapeError, match="features has 1 scenes but points has 2"):
            SparseTensor.from_points(points, [np.zeros((5, 2))], voxel_size=0.1)
        with pytest.raises(ShapeError, match=r"features\[1\] has 3 rows"):
            SparseTensor.from_points(points, [np.zeros((5, 2)), np.zeros((3, 2))], voxel_size=0.1)
        with pytest.raises(ShapeError, match=r"batch must have shape \(9,\)"):
            SparseTensor.from_points(np.zeros((9, 3)), voxel_size=0.1, batch=np.zeros(8, int))

    def test_other(self):
        with pytest.raises(GeomError, match="points must be finite"):
            SparseTensor.from_points(np.full((2, 3), np.nan), voxel_size=0.1)
        with pytest.raises(GeomError, match="voxel_size must be > 0"):
            SparseTensor.from_points(np.zeros((2, 3)), voxel_size=0.0)
        with pytest.raises(ValueError, match="reduce"):
            SparseTensor.from_points(np.zeros((2, 3)), voxel_size=0.1, reduce="max")
        with pytest.raises(TypeError, match="features must be a floating-point"):
            SparseTensor(torch.zeros(1, 3, dtype=torch.int64), np.zeros((1, 4), np.int32))
        with pytest.raises(GeomError, match="sorted"):
            SparseTensor(torch.zeros(2, 1), np.array([[0, 1, 0, 0], [0, 0, 0, 0]], np.int32))
        with pytest.raises(GeomError, match="unique"):
            SparseTensor(torch.zeros(2, 1), np.zeros((2, 4), np.int32))
        model = MinkUNet(3, 4, CONFIGS["MinkUNet14A"])
        st = SparseTensor.from_points(np.zeros((2, 3)), voxel_size=0.1)
        with pytest.raises(GeomError, match="expects 3 input channels, got features with 1"):
            model(st)
        with pytest.raises(TypeError, match="expects a SparseTensor"):
            model(torch.zeros(2, 3))

    def test_non_finite_torch_features_and_non_number_voxel_size(self):
        points = np.zeros((3, 3))
        bad = torch.tensor([[1.0], [float("nan")], [2.0]])
        with pytest.raises(GeomError, match=r"features must be finite, found nan at flat index 1"):
            SparseTensor.from_points(points, bad, voxel_size=0.1)
        inf = torch.tensor([[1.0], [2.0], [float("inf")]])
        with pytest.raises(GeomError, match=r"features\[1\] must be finite, found inf"):
            SparseTensor.from_points([points, points], [torch.zeros(3, 1), inf], voxel_size=0.1)
        for value in ("0.1", True, None, [0.1]):
            with pytest.raises(TypeError, match="voxel_size must be a number"):
                SparseTensor.from_points(points, voxel_size=value)
        assert SparseTensor.from_points(points, voxel_size=np.float32(0.1)).num_sites == 1


def test_autocast_minkunet(device):
    room = box_room_cloud(3_500, size=(1.0, 0.8, 0.6), seed=6)
    points, colors = room.points, room.colors / np.float32(255)
    model = build_backbone("MinkUNet14A", 3, 8).to(device)
    st = SparseTensor.from_points([points], [colors], voxel_size=0.05).to(device)
    reference = model(st).features.detach().float()
    dtype = torch.float16 if device == "cuda" else torch.bfloat16
    with torch.autocast(device, dtype=dtype):
        out = model(st).features
    assert out.dtype == dtype
    out.float().square().mean().backward()
    assert all(p.grad is not None and p.grad.dtype == torch.float32 for p in model.parameters())
    scale = reference.abs().max()
    torch.testing.assert_close(out.float() / scale, reference / scale, rtol=0.1, atol=0.1)


def test_features_on_another_device_than_coords():
    st = SparseTensor.from_points(np.zeros((2, 3)), voxel_size=0.1)
    with pytest.raises(GeomError, match="but the coordinates on"):
        SparseTensor(torch.zeros(1, 1, device="meta"), context=st.context)
