"""Speed and peak memory of the MOS network: mosmap's sparse conv (its compiled CPU core) vs MinkowskiEngine CPU.

    python -m benchmarks.bench_mos [--me-python PYTHON] [--baseline CHECKOUT] [--workload {inference,training}]
                                   [--sizes 100k 300k 330k] [--layers] [--threads T] [--repeats R]

Inputs: real KITTI scans (MOSMAP_DATA/kitti_city_22), scan 10 as the current scan and scans 0-9,
registered with KISS-ICP and moved into the current sensor frame, as the local map; and the same from
an 11-scan `mosmap simulate` drive (HDL-64, true poses). Subsampled to 100k (40k scan) and 300k
(100k scan) points in all, and the KITTI scan to 330k (110k scan: a full HDL-64E scan in the 50 m crop with
a 220k-point local map). Both implementations run the same MapMOS network with the same random
weights (MinkowskiEngine layout, converted with mosmap's converter) on the same saved inputs, each in
its own subprocess with --threads (2) torch threads, taking turns step by step so that both see the same machine
load: inference (points in, logits out) at 100k and 300k, and a training step (forward, BCE loss,
backward, Adam step) at 100k. Reports medians over repeats, ME / mosmap ratios (of the medians, and
the median of the per-round ratios), peak RSS growth over the set-up (VmHWM), and the largest logit
difference between the two. Prints a JSON and a table; the MinkowskiEngine columns need its venv
(tools/build_minkowski.sh, MOSMAP_ME_VENV); without it only mosmap is measured. `--baseline` adds a
third worker running another checkout's mosmap (e.g. main's, to measure a change) in the same turns,
with its own ratio (baseline / ours) and largest logit difference; it runs that checkout's .venv/bin/python
(this venv's editable install maps `mos` to this checkout). `--layers` times every conv,
kernel-map build, BatchNorm and ReLU (ours and the baseline's) and prints a table with FLOPs, bytes and GFLOP/s.

Threads: leave OMP_WAIT_POLICY unset (or ACTIVE). With PASSIVE, mosmap's many short parallel ops
wake sleeping threads each time and run 2.2x slower (KITTI 100k inference 0.32 -> 0.76 s, training
0.75 -> 1.86 s at 2 threads).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from tools import parity

KITTI_CITY = parity.DATA / "kitti_city_22" / "velodyne"
SIZES = {"100k": 100_000, "300k": 300_000, "330k": 330_000}
SCAN_POINTS = {"100k": 40_000, "300k": 100_000, "330k": 110_000}  # the rest is local map
SCAN_ID = 10
DEFAULT_THREADS = 2
WORKLOADS = [  # (data, mode, size)
    ("kitti", "inference", "100k"),
    ("kitti", "inference", "300k"),
    ("kitti", "inference", "330k"),
    ("kitti", "training", "100k"),
    ("sim", "inference", "100k"),
    ("sim", "inference", "300k"),
]


def kitti_drive() -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The first SCAN_ID + 1 real KITTI scans (N, 3) and their KISS-ICP poses world <- sensor (4, 4)."""
    from kiss_icp.config import load_config
    from kiss_icp.kiss_icp import KissICP

    odometry = KissICP(load_config(None))
    frames, poses = [], []
    for i in range(SCAN_ID + 1):
        raw = np.fromfile(KITTI_CITY / f"{i:06d}.bin", np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
        frames.append(odometry.register_frame(raw, np.zeros(0))[0])
        poses.append(odometry.last_pose.copy())
    return frames, poses


def simulated_drive(out_dir: Path) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """SCAN_ID + 1 scans of `mosmap simulate` (HDL-64 street with traffic) and their true poses."""
    from mapping.io.semantic_kitti import SemanticKittiSequence
    from mapping.simulation import simulate

    sequence = SemanticKittiSequence(simulate(out_dir / "sim", "hdl64", SCAN_ID + 1, seed=0).parents[1])
    poses = sequence.poses
    return [sequence[i][:, :3].astype(np.float64) for i in range(SCAN_ID + 1)], list(poses)


def write_inputs(frames: list[np.ndarray], poses: list[np.ndarray], out_dir: Path, name: str) -> dict[str, Path]:
    """Last frame as the scan, the earlier ones moved into its frame as the map; one npz per size."""
    to_current = np.linalg.inv(poses[-1])
    map_points, map_ids = [], []
    for i, (frame, pose) in enumerate(zip(frames[:-1], poses[:-1], strict=True)):
        relative = to_current @ pose
        map_points.append(frame @ relative[:3, :3].T + relative[:3, 3])
        map_ids.append(np.full(len(frame), i, dtype=np.float64))
    map_points, map_ids = np.concatenate(map_points), np.concatenate(map_ids)
    rng = np.random.default_rng(0)
    paths = {}
    for size, total in SIZES.items():
        n_scan = min(SCAN_POINTS[size], len(frames[-1]))
        scan_rows = rng.choice(len(frames[-1]), n_scan, replace=False)
        map_rows = rng.choice(len(map_points), total - n_scan, replace=False)
        paths[size] = out_dir / f"{name}_{size}.npz"
        np.savez(
            paths[size],
            scan_points=frames[-1][scan_rows].astype(np.float32),
            map_points=map_points[map_rows].astype(np.float32),
            map_timestamps=map_ids[map_rows],
            scan_index=np.float64(len(frames) - 1),
        )
    return paths


def worker(impl: str, mode: str, inputs: Path, weights: Path, logits_out: Path) -> None:
    """One workload in this process, driven over stdin: `run` times one step, `finish` reports memory.

    The parent alternates `run` between the mosmap and MinkowskiEngine workers, so that both see the
    same load on a shared machine.
    """
    torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))
    case = np.load(inputs)
    run, network = (_mosmap_runner if impl == "mosmap" else _minkowski_runner)(case, weights, mode)
    layers = time_layers(network) if impl == "mosmap" and os.environ.get("MOSMAP_BENCH_LAYERS") else []
    optimizer = torch.optim.Adam(network.parameters(), lr=1e-4, weight_decay=1e-4)
    parity.reset_peak_rss()
    baseline = parity.rss_kib("VmRSS") / 1024
    print(json.dumps({"ready": True}), flush=True)
    for command in sys.stdin:
        if command.strip() == "finish":
            break
        layers.clear()
        start = time.perf_counter()
        logits = run()
        if mode == "training":
            optimizer.zero_grad()
            labels = (torch.arange(len(logits)) % 7 == 0).float()
            torch.nn.functional.binary_cross_entropy_with_logits(logits, labels).backward()
            optimizer.step()
        print(json.dumps({"time_s": time.perf_counter() - start, "layers": layers}), flush=True)
    if mode == "inference":
        np.save(logits_out, logits.detach().numpy())
    print(json.dumps({"peak_rss_mb": parity.rss_kib("VmHWM") / 1024, "setup_rss_mb": baseline}), flush=True)


def time_layers(network: torch.nn.Module) -> list[dict]:
    """Record each conv, BatchNorm and ReLU of a mosmap network as it runs: seconds, rows, channels, pairs.

    Kernel-map builds (`submanifold_map`, cached per voxel set) are recorded as rows of their own, so a conv's
    time is its arithmetic alone. The list is refilled on every forward pass.
    """
    import mos.sparse.nn as sparse_nn

    layers: list[dict] = []
    build = sparse_nn.submanifold_map

    def timed_build(coords, kernel_size):
        start, cached = time.perf_counter(), ("submanifold", tuple(kernel_size)) in coords.cache
        kernel_map = build(coords, kernel_size)
        if not cached:
            pairs = kernel_map.pairs.shape[1]
            layers.append({"name": f"map {kernel_size}", "kind": "map", "rows": len(coords), "pairs": pairs})
            layers[-1]["seconds"] = time.perf_counter() - start
        return kernel_map

    sparse_nn.submanifold_map = timed_build
    for name, module in network.named_modules():
        kind = type(module).__name__
        if kind not in ("SubmanifoldConv", "StridedConv", "TransposedConv", "BatchNorm", "ReLU", "PointwiseConv"):
            continue

        def before(module, inputs, name=name, kind=kind):
            if kind == "SubmanifoldConv":  # build (or find) the kernel map outside the conv's time
                sparse_nn.submanifold_map(inputs[0].coords, module.kernel_size)
            module._started = time.perf_counter()

        def after(module, inputs, output, name=name, kind=kind):
            seconds = time.perf_counter() - module._started
            rows, cout = output.feats.shape
            row = {"name": name, "kind": kind, "rows": rows, "cin": inputs[0].feats.shape[1], "cout": cout}
            if kind == "SubmanifoldConv":
                row["pairs"] = 2 * inputs[0].coords.cache[("submanifold", module.kernel_size)].pairs.shape[1] + rows
            elif kind in ("StridedConv", "TransposedConv"):
                row["pairs"] = max(rows, inputs[0].feats.shape[0])  # one product per parent voxel
            layers.append({**row, "seconds": seconds})

        module.register_forward_pre_hook(before)
        module.register_forward_hook(after)
    return layers


def _network_inputs(case) -> tuple[torch.Tensor, torch.Tensor]:
    """MapMOS's encoding: (N, 4) float32 [x, y, z, t] (t = 0 scan, -1 map) and (N,) scan indices."""
    scan, map_points = case["scan_points"], case["map_points"]
    times = np.concatenate([np.zeros(len(scan)), -np.ones(len(map_points))])[:, None]
    points = np.hstack([np.vstack([scan, map_points]), times]).astype(np.float32)
    indices = np.concatenate([np.full(len(scan), case["scan_index"]), case["map_timestamps"]]).astype(np.float32)
    return torch.from_numpy(points), torch.from_numpy(indices)


def _mosmap_runner(case, weights: Path, mode: str):
    from mos import MOSConfig, ScanToMapMOS
    from mos.predictor import normalized_age, point_logits

    model = ScanToMapMOS.from_checkpoint(weights)
    model.config = MOSConfig(max_range=None)
    if mode == "inference":
        inputs = (case["scan_points"], case["map_points"], case["map_timestamps"], float(case["scan_index"]))
        return lambda: torch.from_numpy(np.concatenate(model.predict(*inputs))), model.network
    points, indices = _network_inputs(case)
    ages = normalized_age(indices).view(-1, 1)
    model.network.train()
    return lambda: point_logits(model.network, points, ages, model.config.voxel_size), model.network


def _minkowski_runner(case, weights: Path, mode: str):
    from tools.minkowski_net import MEMapMOSNet

    net = MEMapMOSNet()
    net.load_state_dict({k[len("mos.") :]: v.float() for k, v in torch.load(weights)["state_dict"].items()})
    points, indices = _network_inputs(case)
    coordinates = torch.cat([torch.zeros(len(points), 1), points], 1)
    if mode == "inference":
        net.eval()

        def infer():
            with torch.no_grad():
                return net(coordinates, indices)

        return infer, net
    net.train()
    return lambda: net(coordinates, indices), net


def make_minkowski_weights(path: Path) -> None:
    """Seeded random MapMOS weights in MinkowskiEngine's layout, as a Lightning-like checkpoint."""
    from tools.minkowski_net import SEED, MEMapMOSNet, randomize

    net = MEMapMOSNet()
    randomize(net, torch.Generator().manual_seed(SEED))
    torch.save({"state_dict": {"mos." + k: v for k, v in net.state_dict().items()}}, path)


class Worker:
    """A `worker` subprocess (mosmap in this venv, MinkowskiEngine in its own) answering one JSON line a command.

    It runs this file with `root` first on its path, so that a baseline checkout's packages are measured by this
    harness; with `layers` it also times every layer (`time_layers`).
    """

    def __init__(
        self,
        name: str,
        python: str,
        impl: str,
        mode: str,
        paths: tuple[Path, Path, Path, Path],
        threads: int,
        root: Path = parity.ROOT,
        layers: bool = False,
    ):
        """`paths`: inputs, weights, logits out, log; `root`: the checkout whose code the worker runs."""
        inputs, weights, logits, log = paths
        env = dict(os.environ, OMP_NUM_THREADS=str(threads), PYTHONPATH=str(root))
        if layers:
            env["MOSMAP_BENCH_LAYERS"] = "1"
        cmd = [python, str(Path(__file__).resolve()), "--worker", impl, mode, str(inputs), str(weights), str(logits)]
        self.name, self.log = name, log
        self.process = subprocess.Popen(
            cmd,
            cwd=root,
            env=env,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=log.open("w"),
            text=True,
        )
        self.ask(None)

    def ask(self, command: str | None) -> dict:
        if command is not None:
            self.process.stdin.write(command + "\n")
            self.process.stdin.flush()
        line = self.process.stdout.readline()
        if not line:
            raise RuntimeError(f"{self.name} worker failed:\n{self.log.read_text()[-3000:]}")
        return json.loads(line)


def measure(workers: list[Worker], repeats: int) -> dict[str, dict]:
    """Alternate one step per worker (order flipped each round); first round is warm-up."""
    times: dict[str, list[float]] = {w.name: [] for w in workers}
    layers: dict[str, list[list[dict]]] = {w.name: [] for w in workers}
    for round_index in range(repeats + 1):
        for w in workers if round_index % 2 == 0 else workers[::-1]:
            answer = w.ask("run")
            if round_index:
                times[w.name].append(answer["time_s"])
                layers[w.name].append(answer.get("layers", []))
    out = {}
    for w in workers:
        memory = w.ask("finish")
        w.process.wait()
        out[w.name] = {
            "median_s": statistics.median(times[w.name]),
            "times_s": times[w.name],
            "peak_rss_mb": memory["peak_rss_mb"],
            "workload_rss_mb": memory["peak_rss_mb"] - memory["setup_rss_mb"],
        }
        if layers[w.name] and layers[w.name][0]:
            out[w.name]["layers"] = median_layers(layers[w.name])
    return out


def median_layers(rounds: list[list[dict]]) -> list[dict]:
    """One row a layer: its first round's description with the median seconds over rounds, FLOPs, bytes and GFLOP/s.

    FLOPs: 2 Cin Cout a pair (convs; a submanifold conv's pairs count both halves and the centre). Bytes: what
    the layer must move if nothing stays cached: per pair an input row read and an output row read and written
    (4-byte floats) plus 16 bytes of row indices; BatchNorm and ReLU read and write every row.
    """
    rows = []
    for i, row in enumerate(rounds[0]):
        row = dict(row, seconds=statistics.median(r[i]["seconds"] for r in rounds))
        if "cin" in row and "pairs" in row:
            row["gflop"] = 2 * row["pairs"] * row["cin"] * row["cout"] / 1e9
            row["mbytes"] = row["pairs"] * (4 * (row["cin"] + 2 * row["cout"]) + 16) / 1e6
        elif "cin" in row:
            row["mbytes"] = 8 * row["rows"] * row["cout"] / 1e6
        if "gflop" in row:
            row["gflops_per_s"] = row["gflop"] / row["seconds"]
        rows.append(row)
    return rows


def compare(row: dict, other: str, other_logits: Path, our_logits: Path) -> dict:
    """Ratios of `other`'s times to mosmap's (of the medians, median of the per-round ratios) and, for
    inference, the largest logit difference."""
    ours, theirs = row["mosmap"]["times_s"], row[other]["times_s"]
    out = {
        f"{other}_ratio": row[other]["median_s"] / row["mosmap"]["median_s"],
        f"{other}_ratio_paired_median": statistics.median(t / o for t, o in zip(theirs, ours, strict=True)),
    }
    if row["workload"] == "inference":
        out[f"{other}_max_abs_logit_diff"] = float(np.abs(np.load(other_logits) - np.load(our_logits)).max())
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--me-python", default=str(parity.ME_PYTHON), help="default: $MOSMAP_ME_VENV/bin/python")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=DEFAULT_THREADS, help="torch / OpenMP threads per worker")
    parser.add_argument("--json", type=Path, help="also write the results here")
    parser.add_argument("--baseline", type=Path, help="another checkout (e.g. main's) measured in the same turns")
    parser.add_argument("--workload", choices=["inference", "training"], help="measure only these rows")
    parser.add_argument("--sizes", nargs="+", choices=list(SIZES), help="measure only these input sizes")
    parser.add_argument("--layers", action="store_true", help="also time every layer (table of FLOPs and GFLOP/s)")
    args = parser.parse_args()
    with_me = Path(args.me_python).is_file()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        inputs = {
            "kitti": write_inputs(*kitti_drive(), tmp, "kitti"),
            "sim": write_inputs(*simulated_drive(tmp), tmp, "sim"),
        }
        ours_weights = tmp / "mosmap.pt"
        if with_me:
            me_weights = tmp / "mapmos_random.ckpt"
            subprocess.run(
                [args.me_python, "-m", __spec__.name, "--make-me-weights", str(me_weights)],
                check=True,
                cwd=parity.ROOT,
            )
            from mos.checkpoint import convert_mapmos_checkpoint

            convert_mapmos_checkpoint(me_weights, ours_weights)
        else:
            from mos.checkpoint import save_checkpoint
            from mos.config import MOSConfig
            from mos.network import MinkUNet14

            torch.manual_seed(0)
            save_checkpoint(ours_weights, MinkUNet14(), MOSConfig(), {"source": "benchmark random weights"})
        results = []
        chosen = [w for w in WORKLOADS if args.workload in (None, w[1]) and (args.sizes is None or w[2] in args.sizes)]
        for data, mode, size in chosen:
            row = {"data": data, "workload": mode, "points": SIZES[size]}
            impls = [("mosmap", sys.executable, "mosmap", ours_weights, parity.ROOT)]
            impls += [("minkowski", args.me_python, "minkowski", me_weights, parity.ROOT)] if with_me else []
            impls += (
                [("baseline", str(parity.checkout_python(args.baseline)), "mosmap", ours_weights, args.baseline)]
                if args.baseline
                else []
            )
            workers = [
                Worker(
                    name,
                    python,
                    impl,
                    mode,
                    (inputs[data][size], weights, tmp / f"{name}_{data}_{size}.npy", tmp / f"{name}.log"),
                    args.threads,
                    root,
                    args.layers,
                )
                for name, python, impl, weights, root in impls
            ]
            row.update(measure(workers, args.repeats))
            for other in ("minkowski", "baseline"):
                if other in row:
                    logits = (tmp / f"{name}_{data}_{size}.npy" for name in (other, "mosmap"))
                    row.update(compare(row, other, *logits))
            results.append(row)
    report = {
        "threads": args.threads,
        "repeats": args.repeats,
        "torch": torch.__version__,
        "cuda": "not measured (no GPU)",
        "results": results,
    }
    print(json.dumps(report, indent=1))
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))
    print_table(results)
    for row in results:
        if "layers" in row["mosmap"]:
            print_layers(row)


def print_layers(row: dict) -> None:
    """Per-layer table of one workload: ms, GFLOP/s (and the baseline's where measured), FLOPs and bytes."""
    ours, base = row["mosmap"]["layers"], row.get("baseline", {}).get("layers")
    print(f"\nlayers, {row['data']} {row['workload']} {row['points']} points (medians):")
    header = [f"{'layer':28}", f"{'rows':>7}", f"{'cin':>4}", f"{'cout':>4}", f"{'GFLOP':>6}", f"{'MB':>6}"]
    print(" ".join(header + [f"{'ms':>7}", f"{'GF/s':>6}", f"{'base ms':>8}", f"{'base GF/s':>9}"]))
    for i, layer in enumerate(ours):
        other = base[i] if base and i < len(base) and base[i]["name"] == layer["name"] else None
        cells = [
            f"{layer['name'][:28]:28}",
            f"{layer['rows']:7d}",
            f"{layer.get('cin', ''):>4}",
            f"{layer.get('cout', ''):>4}",
            f"{layer['gflop']:6.2f}" if "gflop" in layer else f"{'':6}",
            f"{layer['mbytes']:6.0f}" if "mbytes" in layer else f"{'':6}",
            f"{layer['seconds'] * 1e3:7.1f}",
            f"{layer['gflops_per_s']:6.1f}" if "gflops_per_s" in layer else f"{'':6}",
            f"{other['seconds'] * 1e3:8.1f}" if other else f"{'-':>8}",
            f"{other['gflops_per_s']:9.1f}" if other and "gflops_per_s" in other else f"{'':9}",
        ]
        print(" ".join(cells))
    for kind in ("map", "SubmanifoldConv", "StridedConv", "TransposedConv", "BatchNorm", "ReLU", "PointwiseConv"):
        mine = sum(layer["seconds"] for layer in ours if layer["kind"] == kind)
        theirs = sum(layer["seconds"] for layer in base or [] if layer["kind"] == kind)
        print(f"  {kind:18} {mine * 1e3:7.1f} ms" + (f"   baseline {theirs * 1e3:7.1f} ms" if base else ""))


def print_table(results: list[dict]) -> None:
    columns = ["data", "workload", "points", "mosmap s", "RSS+ MB", "ME s", "RSS+ MB", "ME/ours", "max |dlogit|"]
    columns += ["base s", "base/ours", "|dlogit| base"]
    widths = [5, 10, 7, 9, 8, 7, 8, 7, 12, 7, 9, 13]
    print(" ".join(f"{c:>{w}}" for c, w in zip(columns, widths, strict=True)))
    for r in results:
        ours = r["mosmap"]
        cells = [r["data"], r["workload"], r["points"], f"{ours['median_s']:.3f}", f"{ours['workload_rss_mb']:.0f}"]
        cells += _other_cells(r, "minkowski", with_memory=True) + _other_cells(r, "baseline", with_memory=False)
        print(" ".join(f"{c:>{w}}" for c, w in zip(cells, widths, strict=True)))


def _other_cells(row: dict, other: str, with_memory: bool) -> list[str]:
    """Median, (memory), ratio and logit difference of `other` in `row`, "-" where not measured."""
    if other not in row:
        return ["-"] * (4 if with_memory else 3)
    memory = [f"{row[other]['workload_rss_mb']:.0f}"] if with_memory else []
    diff = row.get(f"{other}_max_abs_logit_diff")
    ratio = f"{row[other + '_ratio']:.2f}x"
    return [f"{row[other]['median_s']:.3f}", *memory, ratio, "-" if diff is None else f"{diff:.1e}"]


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        impl, mode, inputs, weights, logits = sys.argv[2:7]
        worker(impl, mode, Path(inputs), Path(weights), Path(logits))
    elif len(sys.argv) > 1 and sys.argv[1] == "--make-me-weights":
        make_minkowski_weights(Path(sys.argv[2]))
    else:
        main()
