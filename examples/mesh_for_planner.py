"""Turn a drive into a clean, coarse mesh for a planner: chosen TSDF resolution, OBJ output.

    python examples/mesh_for_planner.py DRIVE OUT [--voxel 0.2] [-n N] [--overwrite]

Planners want watertight-ish ground and walls without the ghosts of passing cars: the belief mask keeps
moving objects out, a coarser voxel (0.2 m, truncation three voxels) fills small gaps, and a lower
minimum weight keeps surfaces seen a few times. The mesh is in the first scan's sensor frame, metres.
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
parser.add_argument("--voxel", type=float, default=0.2, help="TSDF voxel size in metres")
parser.add_argument("-n", type=int, default=None, help="process at most N scans")
args = parser.parse_args()

config = PipelineConfig.model_validate(
    {
        "data": {"n_scans": args.n},
        "tsdf": {"voxel_size": args.voxel, "sdf_trunc": 3 * args.voxel, "min_weight": 3.0},
        "outputs": {"mesh_format": "obj", "report": False},
    }
)
try:
    drive = open_drive(args.drive)
    prepare_output(args.out, config, overwrite=args.overwrite)
except (FileExistsError, DataError) as error:
    parser.exit(2, f"error: {error}\n")
StaticMapPipeline(drive, args.out, config).run()
print(f"planner mesh: {args.out / 'meshes' / 'belief.obj'}")
