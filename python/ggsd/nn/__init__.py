"""Sparse 3D convolution in plain PyTorch on the Rust kernel maps, and MinkUNet.

Runs on CPU and CUDA (wherever the model's parameters are), with autocast, installed by
``pip install .`` — no MinkowskiEngine, no custom CUDA code. Weights use MinkowskiEngine's
(kernel_volume, C_in, C_out) layout and module names.

Typical use (training engine)::

    from ggsd.nn import SparseTensor, build_backbone

    model = build_backbone("MinkUNet18A", in_channels=3, out_channels=512).to(device)

    # In a DataLoader worker (CPU): voxelize and build every kernel map the model needs.
    st = SparseTensor.from_points(
        [points_0, points_1],          # per-scene (N_i, 3) float metres (or one (N, 3) + batch=)
        [colors_0, colors_1],          # per-point (N_i, C) features (None: constant 1)
        voxel_size=0.02,
        reduce="mean",                 # or "first"
    ).precompute(model)                # or .precompute(model.kernel_map_keys())
    # (plain tensors and dataclasses: it pickles back to the main process)

    # In the main process:
    st = st.to(device, non_blocking=True)   # a new tensor; coords and kernel maps move with it
    out = model(st)                         # SparseTensor (M, 512) at the input voxels
    per_point = out.to_points()             # (N_0 + N_1, 512) in input point order
    # (== st.point_features(out)); scene i's points are rows st.point_offsets[i]:[i + 1].

Maps not precomputed are built on first use, and every map is built once per batch and shared by
all layers with the same (tensor stride, kernel, stride, dilation) and by the backward pass. On
CUDA coordinates they are built there with torch (:mod:`ggsd.nn.kernel_map`), so a batch can
travel without maps and build them on the GPU::

    st = SparseTensor.from_points(points, colors, voxel_size=0.02)   # in the worker: no maps
    st = st.to("cuda", non_blocking=True).precompute(model)          # torch maps on the GPU

``st.context.map_backend = "torch" | "rust" | "auto"`` picks the builder explicitly. Maps are
:class:`TorchKernelMap` (int32 rows, identity offset implicit, half of a symmetric map stored).

Modules: :class:`SparseConv3d`, :class:`SparseConvTranspose3d`, :class:`SparseBatchNorm`,
:class:`SparseReLU`, :class:`BasicBlock`, :class:`MinkUNet` (:func:`build_backbone` with
``"MinkUNet14A"``, ``"MinkUNet18A"``, ``"MinkUNet34C"``). Functional: :func:`sparse_conv`.
"""

from ggsd.nn.conv import SparseConv3d, SparseConvTranspose3d
from ggsd.nn.functional import count_flops, sparse_conv
from ggsd.nn.kernel_map import build_kernel_map, build_transposed_kernel_map
from ggsd.nn.layers import BasicBlock, SparseBatchNorm, SparseReLU
from ggsd.nn.minkunet import CONFIGS, MinkUNet, MinkUNetConfig, build_backbone
from ggsd.nn.sparse_tensor import MapKey, SparseContext, SparseTensor, TorchKernelMap, cat_features

__all__ = [
    "CONFIGS",
    "BasicBlock",
    "MapKey",
    "MinkUNet",
    "MinkUNetConfig",
    "SparseBatchNorm",
    "SparseContext",
    "SparseConv3d",
    "SparseConvTranspose3d",
    "SparseReLU",
    "SparseTensor",
    "TorchKernelMap",
    "build_backbone",
    "build_kernel_map",
    "build_transposed_kernel_map",
    "cat_features",
    "count_flops",
    "sparse_conv",
]
