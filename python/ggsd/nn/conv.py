"""Sparse 3D convolution modules (MinkowskiEngine semantics and weight layout)."""

from __future__ import annotations

import math
from typing import Optional

import torch
from torch import nn

from ggsd._validate import positive_int
from ggsd.errors import GeomError
from ggsd.nn.functional import linear, sparse_conv
from ggsd.nn.sparse_tensor import MapKey, SparseTensor


class _SparseConvBase(nn.Module):
    transposed = False

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        stride: int = 1,
        dilation: int = 1,
        bias: bool = False,
    ) -> None:
        super().__init__()
        self.in_channels = positive_int("in_channels", in_channels)
        self.out_channels = positive_int("out_channels", out_channels)
        self.kernel_size = positive_int("kernel_size", kernel_size, maximum=9)
        self.stride = positive_int("stride", stride)
        self.dilation = positive_int("dilation", dilation)
        volume = self.kernel_size**3
        # (kernel_volume, in, out), offsets x fastest: MinkowskiEngine's `kernel` layout.
        self.weight = nn.Parameter(torch.empty(volume, self.in_channels, self.out_channels))
        self.bias: Optional[nn.Parameter]
        if bias:
            self.bias = nn.Parameter(torch.empty(self.out_channels))
        else:
            self.register_parameter("bias", None)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Kaiming-normal (fan_out, relu) weights as MinkowskiEngine's networks; zero bias.

        For the (K, C_in, C_out) layout torch's fan_out is K·C_out, the true fan-out.
        """
        nn.init.kaiming_normal_(self.weight, mode="fan_out", nonlinearity="relu")
        if self.bias is not None:
            bound = 1.0 / math.sqrt(self.in_channels * self.weight.shape[0])
            nn.init.uniform_(self.bias, -bound, bound)

    def map_key(self, tensor_stride: int) -> MapKey:
        """The kernel map this layer uses on an input at ``tensor_stride``."""
        return MapKey(tensor_stride, self.kernel_size, self.stride, self.dilation, self.transposed)

    def out_tensor_stride(self, tensor_stride: int) -> int:
        """Tensor stride of the output for an input at ``tensor_stride``."""
        return self.map_key(tensor_stride).out_tensor_stride

    def _is_linear(self) -> bool:
        return self.kernel_size == 1 and self.stride == 1

    def forward(self, x: SparseTensor) -> SparseTensor:
        """Convolves ``x`` (features (M, C_in)) → a sparse tensor with (M', C_out) features."""
        if not isinstance(x, SparseTensor):
            raise TypeError(f"{type(self).__name__} expects a SparseTensor, got {type(x).__name__}")
        if x.features.shape[1] != self.in_channels:
            raise GeomError(
                f"{type(self).__name__} expects {self.in_channels} input channels, "
                f"got features with {x.features.shape[1]}"
            )
        if self._is_linear():
            return x.replace_features(linear(x.features, self.weight, self.bias))
        key = self.map_key(x.tensor_stride)
        if self.transposed and x.tensor_stride % self.stride:
            raise GeomError(
                f"cannot upsample tensor stride {x.tensor_stride} by stride {self.stride}"
            )
        kmap = x.context.kernel_map(key)
        out = sparse_conv(x.features, self.weight, kmap, self.bias)
        return SparseTensor(out, tensor_stride=key.out_tensor_stride, context=x.context)

    def extra_repr(self) -> str:
        return (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
            f"stride={self.stride}, dilation={self.dilation}, bias={self.bias is not None}"
        )


class SparseConv3d(_SparseConvBase):
    """Sparse 3D convolution (``MinkowskiConvolution``).

    Stride 1 is submanifold (outputs at the input sites); stride s > 1 outputs at the input sites
    pooled to stride ``s·tensor_stride`` (``ggsd.geom.downsample``). Odd kernels are centred,
    even kernels cover ``0 … k-1`` from the output site. Kernel 1 at stride 1 is a plain matmul.

    Args:
        in_channels: C_in.
        out_channels: C_out.
        kernel_size: k of the k³ kernel.
        stride: the output's stride relative to the input's.
        dilation: tap spacing in units of the input tensor stride.
        bias: add a learnt (C_out,) bias (MinkowskiEngine's default: no bias).

    Attributes:
        weight: (k³, C_in, C_out) kernel.
        bias: (C_out,) or None.
    """


class SparseConvTranspose3d(_SparseConvBase):
    """Transposed (upsampling) sparse convolution (``MinkowskiConvolutionTranspose``).

    Maps an input at tensor stride t onto the existing coordinates at t / ``stride`` (those the
    encoder produced), as the adjoint of the strided :class:`SparseConv3d` with the same kernel.
    Same arguments and weight layout as :class:`SparseConv3d`.
    """

    transposed = True

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 2,
        stride: int = 2,
        dilation: int = 1,
        bias: bool = False,
    ) -> None:
        super().__init__(in_channels, out_channels, kernel_size, stride, dilation, bias)

    def _is_linear(self) -> bool:
        return False


__all__ = ["SparseConv3d", "SparseConvTranspose3d"]
