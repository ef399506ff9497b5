"""MinkUNet (MinkowskiEngine's ``examples/minkunet.py``) on ggsd's sparse convolution.

Stem conv k5 → four encoder stages (conv k2 s2 + BN + ReLU, then residual blocks) at tensor
strides 2, 4, 8, 16 → four decoder stages (transposed conv k2 s2 + BN + ReLU, concatenation of the
encoder's features at that stride, residual blocks) → a 1×1 head. Module and parameter names
follow MinkowskiEngine (``conv0p1s1``, ``bn0``, ``block1`` …, ``convtr4p16s2`` …, ``final``) so
its checkpoints map one to one (MinkowskiEngine's ``kernel`` is our ``weight``, same layout).
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import nn

from ggsd._validate import positive_int
from ggsd.errors import ConfigError
from ggsd.nn.conv import SparseConv3d, SparseConvTranspose3d
from ggsd.nn.layers import BasicBlock, SparseBatchNorm, SparseReLU
from ggsd.nn.sparse_tensor import MapKey, SparseTensor, cat_features


@dataclass(frozen=True)
class MinkUNetConfig:
    """A MinkUNet architecture: blocks per stage and widths of the 8 stages (encoder, decoder)."""

    layers: tuple[int, int, int, int, int, int, int, int]
    planes: tuple[int, int, int, int, int, int, int, int]
    init_dim: int = 32


#: MinkowskiEngine's configurations (all with BasicBlock), plus ``MinkUNet14S``: MinkUNet14A at
#: half width (about a quarter of the multiply-adds), not one of MinkowskiEngine's — it sizes the
#: CPU demo and the synthetic benchmark, never a paper experiment.
CONFIGS: dict[str, MinkUNetConfig] = {
    "MinkUNet14S": MinkUNetConfig(
        (1, 1, 1, 1, 1, 1, 1, 1), (16, 32, 64, 128, 64, 64, 48, 48), init_dim=16
    ),
    "MinkUNet14A": MinkUNetConfig((1, 1, 1, 1, 1, 1, 1, 1), (32, 64, 128, 256, 128, 128, 96, 96)),
    "MinkUNet18A": MinkUNetConfig((2, 2, 2, 2, 2, 2, 2, 2), (32, 64, 128, 256, 128, 128, 96, 96)),
    "MinkUNet34C": MinkUNetConfig((2, 3, 4, 6, 2, 2, 2, 2), (32, 64, 128, 256, 256, 128, 96, 96)),
}


class MinkUNet(nn.Module):
    """Sparse residual U-Net.

    Args:
        in_channels: input feature width (3 for RGB, 1 for OpenScene's constant input).
        out_channels: output width (512 for LSeg, 768 for OpenSeg).
        config: the architecture (see :data:`CONFIGS`).
        bn_momentum: BatchNorm momentum.
        head_bias: bias of the final 1×1 conv (True in MinkowskiEngine's and OpenScene's code).

    ``forward(x)`` takes a stride-1 :class:`SparseTensor` with (M, in_channels) features and
    returns one on the same sites with (M, out_channels) raw features (normalise in the loss).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        config: MinkUNetConfig,
        *,
        bn_momentum: float = 0.1,
        head_bias: bool = True,
    ) -> None:
        super().__init__()
        self.in_channels = positive_int("in_channels", in_channels)
        self.out_channels = positive_int("out_channels", out_channels)
        self.config = config
        layers, planes, init = config.layers, config.planes, config.init_dim
        m = bn_momentum
        self.conv0p1s1 = SparseConv3d(in_channels, init, kernel_size=5)
        self.bn0 = SparseBatchNorm(init, momentum=m)
        width = init
        # Encoder: stride-2 kernel-2 convs keep the width; the blocks change it.
        for i in range(4):
            stride_in = 2**i
            setattr(self, f"conv{i + 1}p{stride_in}s2", SparseConv3d(width, width, 2, stride=2))
            setattr(self, f"bn{i + 1}", SparseBatchNorm(width, momentum=m))
            setattr(self, f"block{i + 1}", self._make_layer(width, planes[i], layers[i], m))
            width = planes[i]
        # Decoder: upsample, then concatenate the encoder features of that stride.
        skips = (planes[2], planes[1], planes[0], init)
        for j in range(4):
            stride_in = 2 ** (4 - j)
            name = f"convtr{j + 4}p{stride_in}s2"
            setattr(self, name, SparseConvTranspose3d(width, planes[4 + j], 2, stride=2))
            setattr(self, f"bntr{j + 4}", SparseBatchNorm(planes[4 + j], momentum=m))
            block_in = planes[4 + j] + skips[j]
            setattr(
                self, f"block{j + 5}", self._make_layer(block_in, planes[4 + j], layers[4 + j], m)
            )
            width = planes[4 + j]
        self.final = SparseConv3d(width, out_channels, kernel_size=1, bias=head_bias)
        self.relu = SparseReLU(inplace=True)
        self.reset_parameters()

    @staticmethod
    def _make_layer(in_width: int, width: int, blocks: int, momentum: float) -> nn.Sequential:
        # The first block projects (1×1 conv + BN) when the width changes; the rest keep it.
        layers = [BasicBlock(in_width, width, bn_momentum=momentum)]
        layers += [BasicBlock(width, width, bn_momentum=momentum) for _ in range(blocks - 1)]
        return nn.Sequential(*layers)

    def reset_parameters(self) -> None:
        """MinkowskiEngine's init: kaiming-normal (fan_out, relu) kernels, BN weight 1 / bias 0."""
        for module in self.modules():
            if isinstance(module, (SparseConv3d, SparseConvTranspose3d)):
                module.reset_parameters()
            elif isinstance(module, SparseBatchNorm):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)

    def kernel_map_keys(self) -> list[MapKey]:
        """Every kernel map a forward pass builds, in build order (for ``SparseTensor.precompute``).

        Stem k5 at stride 1; per encoder level a k2 s2 map and the k3 submanifold map of the new
        stride; per decoder level a transposed k2 s2 map (the k3 maps at the finer strides are
        shared with the encoder, the stride-1 one is built last).
        """
        keys = [MapKey(1, 5)]
        for i in range(4):
            keys += [MapKey(2**i, 2, 2), MapKey(2 ** (i + 1), 3)]
        for j in range(4):
            keys.append(MapKey(2 ** (4 - j), 2, 2, 1, True))
        keys.append(MapKey(1, 3))
        return keys

    def forward(self, x: SparseTensor) -> SparseTensor:
        """(M, in_channels) at stride 1 → (M, out_channels) on the same sites."""
        if not isinstance(x, SparseTensor):
            raise TypeError(f"MinkUNet expects a SparseTensor, got {type(x).__name__}")
        if x.tensor_stride != 1:
            raise ConfigError(f"MinkUNet expects a stride-1 input, got {x.tensor_stride}")
        out = self.relu(self.bn0(self.conv0p1s1(x)))
        skips = [out]
        for i in range(4):
            out = getattr(self, f"conv{i + 1}p{2**i}s2")(out)
            out = self.relu(getattr(self, f"bn{i + 1}")(out))
            out = getattr(self, f"block{i + 1}")(out)
            skips.append(out)
        for j in range(4):
            out = getattr(self, f"convtr{j + 4}p{2 ** (4 - j)}s2")(out)
            out = self.relu(getattr(self, f"bntr{j + 4}")(out))
            out = cat_features(out, skips[3 - j])
            out = getattr(self, f"block{j + 5}")(out)
        return self.final(out)

    def extra_repr(self) -> str:
        """The channel widths."""
        return f"in_channels={self.in_channels}, out_channels={self.out_channels}"


def build_backbone(name: str, in_channels: int, out_channels: int) -> MinkUNet:
    """Builds a MinkUNet by MinkowskiEngine's name.

    Args:
        name: ``"MinkUNet14A"``, ``"MinkUNet18A"`` (the paper's student), ``"MinkUNet34C"``, or
            ``"MinkUNet14S"`` (half-width 14A for CPU demos).
        in_channels: input feature width (3 for RGB).
        out_channels: output width (512 LSeg, 768 OpenSeg).

    Raises:
        ConfigError: unknown ``name`` (the valid ones are listed).
    """
    if name not in CONFIGS:
        raise ConfigError(f"unknown backbone {name!r}; choose one of {sorted(CONFIGS)}")
    return MinkUNet(in_channels, out_channels, CONFIGS[name])


__all__ = ["CONFIGS", "MinkUNet", "MinkUNetConfig", "build_backbone"]
