"""Clean a folder of LiDAR scans into a static mesh from Python.

    python examples/clean_bin_folder.py SCANS OUT [-n N] [--overwrite]

SCANS is a KITTI-style sequence folder (SCANS/velodyne/*.bin) or any folder of .bin/.pcd/.ply scans
(read by kiss-icp's generic dataloader). OUT gets meshes/belief.ply, labels/, static_map.ply, report.md;
an OUT that holds an earlier run is refused unless --overwrite.
"""

import argparse
from pathlib import Path

from mapping.datasets import open_drive
from mapping.pipeline import PipelineConfig, StaticMapPipeline, prepare_output
from mosmap_common import DataError

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("scans", type=Path)
parser.add_argument("out", type=Path)
parser.add_argument("--overwrite", action="store_true", help="replace an earlier run's outputs in OUT")
parser.add_argument("-n", type=int, default=None, help="process at most N scans")
args = parser.parse_args()

dataloader = None if (args.scans / "velodyne").is_dir() else "generic"
config = PipelineConfig.model_validate({"data": {"dataloader": dataloader, "n_scans": args.n}})
try:
    drive = open_drive(args.scans, config.data.dataloader)
    prepare_output(args.out, config, overwrite=args.overwrite)
except (FileExistsError, DataError) as error:
    parser.exit(2, f"error: {error}\n")
metrics = StaticMapPipeline(drive, args.out, config).run(
    progress=lambda p: print(f"\rscan {p.done}/{p.total} ({p.hz:.2f} Hz)", end="", flush=True)
)
print(f"\n{metrics['scans']} scans -> {args.out / 'meshes' / 'belief.ply'}")
