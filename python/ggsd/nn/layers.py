"""Point-wise layers on sparse tensors and the residual BasicBlock."""

from __future__ import annotations

from typing import Optional

from torch import nn

from ggsd.nn.conv import SparseConv3d
from ggsd.nn.sparse_tensor import MapKey, SparseTensor


class SparseBatchNorm(nn.BatchNorm1d):
    """Batch normalisation over the sites of a sparse tensor (``MinkowskiBatchNorm``).

    Args:
        num_features: channels C.
        eps: added to the variance.
        momentum: running-statistics momentum (0.1, MinkowskiEngine's ``bn_momentum``).
    """

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        """Normalises the (M, C) features of ``x``."""
        return x.replace_features(super().forward(x.features))


class SparseReLU(nn.ReLU):
    """ReLU of the features of a sparse tensor.

    Args:
        inplace: overwrite the input features (autograd raises if they are still needed).
    """

    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        """Applies ReLU to the (M, C) features of ``x``."""
        return x.replace_features(super().forward(x.features))


class BasicBlock(nn.Module):
    """The residual block of MinkowskiEngine's ResNets: conv3-BN-ReLU-conv3-BN (+ shortcut), ReLU.

    Args:
        in_channels: C_in.
        out_channels: C_out.
        stride: stride of the first convolution.
        dilation: dilation of both convolutions.
        bn_momentum: BatchNorm momentum.
        downsample: the shortcut; default a 1×1 conv + BN whenever the width or stride changes
            (MinkowskiEngine's ``_make_layer``), else the identity.
    """

    expansion = 1

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        stride: int = 1,
        dilation: int = 1,
        bn_momentum: float = 0.1,
        downsample: Optional[nn.Module] = None,
    ) -> None:
        super().__init__()
        self.conv1 = SparseConv3d(in_channels, out_channels, 3, stride=stride, dilation=dilation)
        self.norm1 = SparseBatchNorm(out_channels, momentum=bn_momentum)
        self.conv2 = SparseConv3d(out_channels, out_channels, 3, stride=1, dilation=dilation)
        self.norm2 = SparseBatchNorm(out_channels, momentum=bn_momentum)
        self.relu = SparseReLU(inplace=True)
        if downsample is None and (stride != 1 or in_channels != out_channels):
            downsample = nn.Sequential(
                SparseConv3d(in_channels, out_channels, 1, stride=stride),
                SparseBatchNorm(out_channels, momentum=bn_momentum),
            )
        self.downsample = downsample

    def kernel_map_keys(self, tensor_stride: int) -> list[MapKey]:
        """The kernel maps this block uses on an input at ``tensor_stride``, in build order."""
        keys = [self.conv1.map_key(tensor_stride)]
        keys.append(self.conv2.map_key(self.conv1.out_tensor_stride(tensor_stride)))
        return keys

    def forward(self, x: SparseTensor) -> SparseTensor:
        """Residual block on ``x`` (M, C_in) → (M', C_out)."""
        out = self.relu(self.norm1(self.conv1(x)))
        out = self.norm2(self.conv2(out))
        residual = x if self.downsample is None else self.downsample(x)
        # In place: BatchNorm's backward keeps its input, not its output, and ReLU keeps its own.
        out.features.add_(residual.features)
        return self.relu(out)


__all__ = ["BasicBlock", "SparseBatchNorm", "SparseReLU"]
