"""Golden MinkowskiEngine outputs for mosmap's parity tests (run in the MinkowskiEngine venv).

    /work/me-venv/bin/python tools/make_minkowski_fixtures.py [--data ../shared/data] [--out tests/fixtures/minkowski]

Builds MapMOS's network in MinkowskiEngine 0.5.4 (MinkUNet14 with MapMOS's changes: 5x5x5x1 stem,
2x2x2x1 strides, D=4; written here from MapMOS's published architecture), gives it seeded random
weights and BatchNorm statistics, and runs MapMOS's input encoding on a few thousand real KITTI
points (a scan and three earlier scans as the map, identity poses). Writes:
  mapmos_random.ckpt  Lightning-like {"state_dict": {"mos.MinkUNet.*": ...}} in ME's layout; values
                      are float16-representable and stored as float16 to keep the file small
  case.npz            scan/map points, map timestamps, scan index, ME's eval logits, ME's train-mode
                      logits and weight gradients, and ME's kernel-slot offsets (probed)
The mosmap side (tests/test_minkowski_parity.py) needs no MinkowskiEngine.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import MinkowskiEngine as ME
import numpy as np
import torch
from torch import nn

SEED = 20231
SCAN_ID = 10
MAP_IDS = (7, 8, 9)
CROP_M = 14.0
SCAN_POINTS = 3000
MAP_POINTS_PER_SCAN = 1300
VOXEL = 0.1
GRADIENT_PARAMS = (
    "conv0p1s1.kernel",
    "block1.0.conv1.kernel",
    "convtr7p2s2.kernel",
    "block8.0.downsample.0.kernel",
    "final.kernel",
)


def space_time(m: int, n: int) -> list[int]:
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


def load_points(data: Path, scan_id: int, count: int, rng: np.random.Generator) -> np.ndarray:
    points = np.fromfile(data / "kitti_city_22" / "velodyne" / f"{scan_id:06d}.bin", np.float32).reshape(-1, 4)[:, :3]
    points = points[(np.abs(points[:, 0]) < CROP_M) & (np.abs(points[:, 1]) < CROP_M)]
    return points[rng.choice(len(points), count, replace=False)]


def probe_submanifold_offsets(kernel_size: list[int]) -> np.ndarray:
    """ME's offset of each kernel slot: the input a one-hot kernel slot reads for the centre output."""
    grid = torch.stack(torch.meshgrid(*[torch.arange(k) - k // 2 for k in kernel_size], indexing="ij"), -1).view(-1, 4)
    n = len(grid)
    coords = torch.cat([torch.zeros(n, 1, dtype=torch.int32), grid.int()], 1)
    x = ME.SparseTensor(torch.arange(1, n + 1, dtype=torch.float32).view(-1, 1), coordinates=coords)
    conv = ME.MinkowskiConvolution(1, 1, kernel_size=kernel_size, dimension=4)
    offsets = []
    for slot in range(n):
        with torch.no_grad():
            conv.kernel.zero_()
            conv.kernel[slot] = 1.0
        y = conv(x).features_at_coordinates(torch.zeros(1, 5))
        offsets.append(grid[int(y.item()) - 1].tolist())
    return np.array(offsets)


def probe_stride_offsets(transposed: bool) -> np.ndarray:
    """ME's parity (px, py, pz) of each 2x2x2x1 kernel slot, for the stride-2 conv or its transpose."""
    block = torch.tensor([[x, y, z, 0] for z in range(2) for y in range(2) for x in range(2)])
    coords = torch.cat([torch.zeros(8, 1, dtype=torch.int32), block.int()], 1)
    kwargs = dict(kernel_size=space_time(2, 1), stride=space_time(2, 1), dimension=4)
    down = ME.MinkowskiConvolution(1, 1, **kwargs)
    up = ME.MinkowskiConvolutionTranspose(1, 1, **kwargs)
    x = ME.SparseTensor(torch.arange(1, 9, dtype=torch.float32).view(-1, 1), coordinates=coords)
    parities = []
    for slot in range(8):
        with torch.no_grad():
            down.kernel.zero_()
            up.kernel.zero_()
            if transposed:
                down.kernel.fill_(1.0)
                up.kernel[slot] = 1.0
            else:
                down.kernel[slot] = 1.0
        if transposed:
            y = up(down(x))
            row = int((y.F[:, 0] != 0).nonzero()[0])
            parities.append(y.C[row, 1:4].tolist())
        else:
            parities.append(block[int(down(x).F.sum().item()) - 1, :3].tolist())
    return np.array(parities)


def main() -> None:
    here = Path(__file__).resolve().parents[1]
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=here.parent / "shared" / "data")
    parser.add_argument("--out", type=Path, default=here / "tests" / "fixtures" / "minkowski")
    args = parser.parse_args()
    torch.set_num_threads(2)
    rng = np.random.default_rng(SEED)
    generator = torch.Generator().manual_seed(SEED)

    scan = load_points(args.data, SCAN_ID, SCAN_POINTS, rng)
    maps = [load_points(args.data, i, MAP_POINTS_PER_SCAN, rng) for i in MAP_IDS]
    map_points = np.concatenate(maps)
    map_timestamps = np.concatenate([np.full(len(m), i, dtype=np.float64) for m, i in zip(maps, MAP_IDS, strict=True)])

    net = MEMapMOSNet()
    randomize(net, generator)
    # saved before the training-mode pass below updates the BatchNorm running statistics
    state = {"mos." + k: v.clone().half() if v.is_floating_point() else v.clone() for k, v in net.state_dict().items()}
    ones = np.ones((len(scan) + len(map_points), 1), np.float32)
    times = np.concatenate([np.zeros(len(scan)), -np.ones(len(map_points))])[:, None].astype(np.float32)
    coordinates = torch.from_numpy(np.hstack([0 * ones, np.vstack([scan, map_points]), times]))
    indices = torch.from_numpy(np.concatenate([np.full(len(scan), SCAN_ID), map_timestamps]).astype(np.float32))

    net.eval()
    with torch.no_grad():
        eval_logits = net(coordinates, indices).numpy()
    net.train()
    train_logits = net(coordinates, indices)
    upstream = torch.randn(train_logits.shape, generator=generator)
    (train_logits * upstream).sum().backward()
    params = dict(net.MinkUNet.named_parameters())

    args.out.mkdir(parents=True, exist_ok=True)
    torch.save(
        {"epoch": 0, "global_step": 0, "pytorch-lightning_version": "1.6.4", "state_dict": state},
        args.out / "mapmos_random.ckpt",
    )
    np.savez_compressed(
        args.out / "case.npz",
        scan_points=scan,
        map_points=map_points,
        map_timestamps=map_timestamps,
        scan_index=np.float64(SCAN_ID),
        eval_scan_logits=eval_logits[: len(scan)],
        eval_map_logits=eval_logits[len(scan) :],
        train_logits=train_logits.detach().numpy(),
        upstream=upstream.numpy(),
        **{"grad/" + k: params[k].grad.numpy() for k in GRADIENT_PARAMS},
        offsets_3333=probe_submanifold_offsets([3, 3, 3, 3]),
        offsets_5551=probe_submanifold_offsets([5, 5, 5, 1]),
        parities_stride=probe_stride_offsets(transposed=False),
        parities_transposed=probe_stride_offsets(transposed=True),
        minkowski_version=np.array(ME.__version__),
        torch_version=np.array(torch.__version__),
    )
    print(
        f"wrote {args.out}: {len(scan)} scan + {len(map_points)} map points, "
        f"eval logits std {eval_logits.std():.3f}, range [{eval_logits.min():.3f}, {eval_logits.max():.3f}]"
    )


if __name__ == "__main__":
    main()
