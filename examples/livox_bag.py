"""Clean a Livox bag (livox_ros_driver or livox_ros_driver2 CustomMsg, ROS 1 or ROS 2) into a static mesh.

    python examples/livox_bag.py BAG OUT [--topic T] [--scan-period S] [-n N] [--overwrite]

The driver publishes a frame every 100 ms by default, or smaller packets: consecutive messages whose timebase
falls in one --scan-period (default 0.1 s) make one scan, each point timed by its offset_time. The odometry
takes the `livox` preset (finer map, 50 m range, no deskewing: mapping/presets/livox.yaml). The same as
`mosmap run BAG --out OUT --dataloader rosbag --config livox --set data.scan_period=S`.
"""

import argparse
from pathlib import Path

from mapping.datasets import open_drive
from mapping.pipeline import PipelineConfig, StaticMapPipeline, prepare_output
from mosmap_common import DataError

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("bag", type=Path)
parser.add_argument("out", type=Path)
parser.add_argument("--topic", default=None, help="the CustomMsg topic (default: the bag's only point-cloud one)")
parser.add_argument("--scan-period", type=float, default=0.1, help="seconds of packets merged into one scan")
parser.add_argument("-n", type=int, default=None, help="process at most N scans")
parser.add_argument("--overwrite", action="store_true", help="replace an earlier run's outputs in OUT")
args = parser.parse_args()

config = PipelineConfig.load("livox").with_overrides(
    {
        "data.dataloader": "rosbag",
        "data.topic": args.topic,
        "data.scan_period": args.scan_period,
        "data.n_scans": args.n,
    }
)
try:
    data = config.data
    drive = open_drive(args.bag, data.dataloader, topic=data.topic, scan_period=data.scan_period)
    prepare_output(args.out, config, overwrite=args.overwrite)
except (FileExistsError, DataError, ValueError) as error:
    parser.exit(2, f"error: {error}\n")
metrics = StaticMapPipeline(drive, args.out, config).run()
print(f"{metrics['scans']} Livox scans of {drive.topic} -> {args.out / 'meshes' / 'belief.ply'}")
