"""Golden MinkowskiEngine outputs for mosmap's parity tests (run in the MinkowskiEngine venv, from the
repository root):

    $MOSMAP_ME_VENV/bin/python -m tools.make_minkowski_fixtures [--data DIR] [--out tests/fixtures/minkowski]

Builds MapMOS's network in MinkowskiEngine 0.5.4 (tools.minkowski_net), gives it seeded random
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

from tools.minkowski_net import SEED, MEMapMOSNet, randomize, space_time
from tools.parity import DATA, ROOT

SCAN_ID = 10
MAP_IDS = (7, 8, 9)
CROP_M = 14.0
SCAN_POINTS = 3000
MAP_POINTS_PER_SCAN = 1300
GRADIENT_PARAMS = (
    "conv0p1s1.kernel",
    "block1.0.conv1.kernel",
    "convtr7p2s2.kernel",
    "block8.0.downsample.0.kernel",
    "final.kernel",
)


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
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DATA, help="real scans (default MOSMAP_DATA)")
    parser.add_argument("--out", type=Path, default=ROOT / "tests" / "fixtures" / "minkowski")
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
