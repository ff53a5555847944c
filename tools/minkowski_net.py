"""MapMOS's network in MinkowskiEngine 0.5.4: the oracle of the parity fixtures and of benchmarks/bench_mos.py.

MinkUNet14 with MapMOS's changes (5x5x5x1 stem, 2x2x2x1 strides, D=4), written from MapMOS's published
architecture with MapMOS's module names, so its state dict is a MapMOS checkpoint's. Imports
MinkowskiEngine: only the MinkowskiEngine venv (tools/build_minkowski.sh, MOSMAP_ME_VENV) loads it.
"""

import MinkowskiEngine as ME
import torch
from torch import nn

SEED = 20231
VOXEL = 0.1


def space_time(m: int, n: int) -> list[int]:
    """A 4D kernel or stride size: m in x, y and z, n in time."""
    return [m, m, m, n]


class MEBasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.conv1 = ME.MinkowskiConvolution(cin, cout, kernel_size=3, dimension=4)
        self.norm1 = ME.MinkowskiBatchNorm(cout)
        self.conv2 = ME.MinkowskiConvolution(cout, cout, kernel_size=3, dimension=4)
        self.norm2 = ME.MinkowskiBatchNorm(cout)
        self.relu = ME.MinkowskiReLU()
        self.downsample = None
        if cin != cout:
            self.downsample = nn.Sequential(
                ME.MinkowskiConvolution(cin, cout, kernel_size=1, dimension=4), ME.MinkowskiBatchNorm(cout)
            )

    def forward(self, x):
        out = self.norm2(self.conv2(self.relu(self.norm1(self.conv1(x)))))
        return self.relu(out + (x if self.downsample is None else self.downsample(x)))


class MEMinkUNet14(nn.Module):
    """MapMOS's CustomMinkUNet14 in MinkowskiEngine, with MapMOS's module names."""

    def __init__(self):
        super().__init__()
        p, i = (8, 16, 32, 64, 64, 32, 16, 8), 8

        def down(c):
            return ME.MinkowskiConvolution(c, c, kernel_size=space_time(2, 1), stride=space_time(2, 1), dimension=4)

        def up(a, b):
            return ME.MinkowskiConvolutionTranspose(
                a, b, kernel_size=space_time(2, 1), stride=space_time(2, 1), dimension=4
            )

        self.conv0p1s1 = ME.MinkowskiConvolution(1, i, kernel_size=space_time(5, 1), dimension=4)
        self.bn0 = ME.MinkowskiBatchNorm(i)
        self.conv1p1s2, self.bn1 = down(i), ME.MinkowskiBatchNorm(i)
        self.block1 = nn.Sequential(MEBasicBlock(i, p[0]))
        self.conv2p2s2, self.bn2 = down(p[0]), ME.MinkowskiBatchNorm(p[0])
        self.block2 = nn.Sequential(MEBasicBlock(p[0], p[1]))
        self.conv3p4s2, self.bn3 = down(p[1]), ME.MinkowskiBatchNorm(p[1])
        self.block3 = nn.Sequential(MEBasicBlock(p[1], p[2]))
        self.conv4p8s2, self.bn4 = down(p[2]), ME.MinkowskiBatchNorm(p[2])
        self.block4 = nn.Sequential(MEBasicBlock(p[2], p[3]))
        self.convtr4p16s2, self.bntr4 = up(p[3], p[4]), ME.MinkowskiBatchNorm(p[4])
        self.block5 = nn.Sequential(MEBasicBlock(p[4] + p[2], p[4]))
        self.convtr5p8s2, self.bntr5 = up(p[4], p[5]), ME.MinkowskiBatchNorm(p[5])
        self.block6 = nn.Sequential(MEBasicBlock(p[5] + p[1], p[5]))
        self.convtr6p4s2, self.bntr6 = up(p[5], p[6]), ME.MinkowskiBatchNorm(p[6])
        self.block7 = nn.Sequential(MEBasicBlock(p[6] + p[0], p[6]))
        self.convtr7p2s2, self.bntr7 = up(p[6], p[7]), ME.MinkowskiBatchNorm(p[7])
        self.block8 = nn.Sequential(MEBasicBlock(p[7] + i, p[7]))
        self.final = ME.MinkowskiConvolution(p[7], 1, kernel_size=1, bias=True, dimension=4)
        self.relu = ME.MinkowskiReLU()

    def forward(self, x):
        r = self.relu
        p1 = r(self.bn0(self.conv0p1s1(x)))
        b1 = self.block1(r(self.bn1(self.conv1p1s2(p1))))
        b2 = self.block2(r(self.bn2(self.conv2p2s2(b1))))
        b3 = self.block3(r(self.bn3(self.conv3p4s2(b2))))
        out = self.block4(r(self.bn4(self.conv4p8s2(b3))))
        out = self.block5(ME.cat(r(self.bntr4(self.convtr4p16s2(out))), b3))
        out = self.block6(ME.cat(r(self.bntr5(self.convtr5p8s2(out))), b2))
        out = self.block7(ME.cat(r(self.bntr6(self.convtr6p4s2(out))), b1))
        out = self.block8(ME.cat(r(self.bntr7(self.convtr7p2s2(out))), p1))
        return self.final(out)


class MEMapMOSNet(nn.Module):
    """MapMOS's MapMOSNet.forward: float coordinates [b, x, y, z, t] and scan indices -> point logits."""

    def __init__(self):
        super().__init__()
        self.MinkUNet = MEMinkUNet14()

    def forward(self, coordinates: torch.Tensor, indices: torch.Tensor) -> torch.Tensor:
        coordinates = torch.div(coordinates, torch.tensor([1.0, VOXEL, VOXEL, VOXEL, 1.0]))
        i_max, i_min = indices.max(), indices.min()
        feats = torch.ones_like(indices) if i_max == i_min else 1 + (i_max - indices) / (i_max - i_min)
        field = ME.TensorField(features=feats.reshape(-1, 1), coordinates=coordinates)
        return self.MinkUNet(field.sparse()).slice(field).features.reshape(-1)


def randomize(net: nn.Module, generator: torch.Generator) -> None:
    """Seeded weights (kaiming-like scale) and BatchNorm statistics, rounded to float16 values."""
    with torch.no_grad():
        for name, param in net.named_parameters():
            if name.endswith("kernel"):
                fan_out = param.shape[0] * param.shape[-1] if param.dim() == 3 else param.shape[-1]
                param.copy_(torch.randn(param.shape, generator=generator) * (2.0 / fan_out) ** 0.5)
            elif name.endswith("bn.weight"):
                param.copy_(torch.rand(param.shape, generator=generator) + 0.5)
            else:
                param.copy_(torch.rand(param.shape, generator=generator) * 0.2 - 0.1)
        for name, buf in net.named_buffers():
            if name.endswith("running_mean"):
                buf.copy_(torch.rand(buf.shape, generator=generator) * 0.2 - 0.1)
            elif name.endswith("running_var"):
                buf.copy_(torch.rand(buf.shape, generator=generator) + 0.5)
        for tensor in list(net.parameters()) + list(net.buffers()):
            if tensor.is_floating_point():
                tensor.copy_(tensor.half().float())
