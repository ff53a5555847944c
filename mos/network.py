"""MapMOS's CustomMinkUNet14 (D=4) on mos.sparse: 1,846,977 parameters.

MinkowskiEngine's MinkUNet14 with MapMOS's changes (Mersch et al., RA-L 2023; PRBonn/MapMOS
src/mapmos/minkunet.py): channels 8-16-32-64 | 64-32-16-8, one BasicBlock per stage, a 5x5x5x1 stem,
four 2x2x2x1 stride-2 convs and four 2x2x2x1 transposed convs (time is never strided), 3x3x3x3 convs
in every block, U-Net skips by concatenation and a final 1x1 conv to one logit. Module names match
MapMOS's, so a MapMOS state dict converts by renaming (see mos.checkpoint).
"""

from __future__ import annotations

from torch import nn

from mos.sparse import (
    BatchNorm,
    PointwiseConv,
    ReLU,
    SparseTensor,
    StridedConv,
    SubmanifoldConv,
    TransposedConv,
    cat,
)

BLOCK_KERNEL = (3, 3, 3, 3)
STEM_KERNEL = (5, 5, 5, 1)


class BasicBlock(nn.Module):
    """Residual unit: conv-BN-ReLU-conv-BN plus a 1x1 conv-BN shortcut where channels change, ReLU."""

    def __init__(self, in_channels: int, channels: int):
        super().__init__()
        self.conv1 = SubmanifoldConv(in_channels, channels, BLOCK_KERNEL)
        self.norm1 = BatchNorm(channels)
        self.conv2 = SubmanifoldConv(channels, channels, BLOCK_KERNEL)
        self.norm2 = BatchNorm(channels)
        self.relu = ReLU()
        self.downsample = None
        if in_channels != channels:
            self.downsample = nn.Sequential(PointwiseConv(in_channels, channels), BatchNorm(channels))

    def forward(self, x: SparseTensor) -> SparseTensor:
        out = self.norm2(self.conv2(self.relu(self.norm1(self.conv1(x)))))
        residual = x if self.downsample is None else self.downsample(x)
        return self.relu(out.with_feats(out.feats + residual.feats))


class MinkUNet14(nn.Module):
    """Sparse 4D U-Net: (N, 1) age features on 4D voxels -> (N, 1) moving logits on the same voxels."""

    PLANES = (8, 16, 32, 64, 64, 32, 16, 8)
    INIT_DIM = 8

    def __init__(self, in_channels: int = 1, out_channels: int = 1):
        super().__init__()
        p, init = self.PLANES, self.INIT_DIM
        self.conv0p1s1 = SubmanifoldConv(in_channels, init, STEM_KERNEL)
        self.bn0 = BatchNorm(init)
        self.conv1p1s2, self.bn1 = StridedConv(init, init), BatchNorm(init)
        self.block1 = BasicBlock(init, p[0])
        self.conv2p2s2, self.bn2 = StridedConv(p[0], p[0]), BatchNorm(p[0])
        self.block2 = BasicBlock(p[0], p[1])
        self.conv3p4s2, self.bn3 = StridedConv(p[1], p[1]), BatchNorm(p[1])
        self.block3 = BasicBlock(p[1], p[2])
        self.conv4p8s2, self.bn4 = StridedConv(p[2], p[2]), BatchNorm(p[2])
        self.block4 = BasicBlock(p[2], p[3])
        self.convtr4p16s2, self.bntr4 = TransposedConv(p[3], p[4]), BatchNorm(p[4])
        self.block5 = BasicBlock(p[4] + p[2], p[4])
        self.convtr5p8s2, self.bntr5 = TransposedConv(p[4], p[5]), BatchNorm(p[5])
        self.block6 = BasicBlock(p[5] + p[1], p[5])
        self.convtr6p4s2, self.bntr6 = TransposedConv(p[5], p[6]), BatchNorm(p[6])
        self.block7 = BasicBlock(p[6] + p[0], p[6])
        self.convtr7p2s2, self.bntr7 = TransposedConv(p[6], p[7]), BatchNorm(p[7])
        self.block8 = BasicBlock(p[7] + init, p[7])
        self.final = PointwiseConv(p[7], out_channels, bias=True)
        self.relu = ReLU()

    def forward(self, x: SparseTensor) -> SparseTensor:
        relu = self.relu
        out_p1 = relu(self.bn0(self.conv0p1s1(x)))
        out_b1p2 = self.block1(relu(self.bn1(self.conv1p1s2(out_p1))))
        out_b2p4 = self.block2(relu(self.bn2(self.conv2p2s2(out_b1p2))))
        out_b3p8 = self.block3(relu(self.bn3(self.conv3p4s2(out_b2p4))))
        out = self.block4(relu(self.bn4(self.conv4p8s2(out_b3p8))))
        out = self.block5(cat(relu(self.bntr4(self.convtr4p16s2(out, out_b3p8.coords))), out_b3p8))
        out = self.block6(cat(relu(self.bntr5(self.convtr5p8s2(out, out_b2p4.coords))), out_b2p4))
        out = self.block7(cat(relu(self.bntr6(self.convtr6p4s2(out, out_b1p2.coords))), out_b1p2))
        out = self.block8(cat(relu(self.bntr7(self.convtr7p2s2(out, out_p1.coords))), out_p1))
        return self.final(out)


def count_parameters(module: nn.Module) -> int:
    """Number of trainable scalars."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
