"""Clean a Livox (solid-state, non-repetitive pattern) drive: the odometry settings such sensors need.

    python examples/livox_drive.py DRIVE OUT [-n N] [--overwrite]

Livox sensors have a small field of view and no sweep: KISS-ICP tracks them better with a finer map
(0.25 m voxels) and a shorter range (50 m), and there is nothing to deskew. The local map follows the
odometry voxel, so it is finer too. Those settings are the `livox` preset (mapping/presets/livox.yaml), the
same as `mosmap run DRIVE --out OUT --config livox`.
"""

import argparse
from pathlib import Path

from mapping.datasets import open_drive
from mapping.pipeline import PipelineConfig, StaticMapPipeline, prepare_output
from mosmap_common import DataError

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("drive", type=Path)
parser.add_argument("out", type=Path)
parser.add_argument("--overwrite", action="store_true", help="replace an earlier run's outputs in OUT")
parser.add_argument("-n", type=int, default=None, help="process at most N scans")
args = parser.parse_args()

config = PipelineConfig.load("livox").with_overrides({"data.n_scans": args.n})  # None: every scan
try:
    drive = open_drive(args.drive)
    prepare_output(args.out, config, overwrite=args.overwrite)
except (FileExistsError, DataError) as error:
    parser.exit(2, f"error: {error}\n")
metrics = StaticMapPipeline(drive, args.out, config).run()
print(f"{metrics['scans']} Livox scans -> {args.out / 'meshes' / 'belief.ply'}")
