"""Clean a ROS 2 bag (sqlite3 or mcap) of a spinning LiDAR's sensor_msgs/PointCloud2 into a static mesh.

    python examples/ros2_bag.py BAG OUT [--topic T] [-n N] [--deskew] [--overwrite]

BAG is the bag's folder (BAG/metadata.yaml and its .db3 or .mcap files), a lone .mcap file, or a ROS 1 .bag.
The bag's only point-cloud topic is taken, or the one --topic names. Per-point times (Velodyne `time`, Ouster
`t`, Hesai `timestamp`, ...) let --deskew motion-compensate each sweep. The same as
`mosmap run BAG --out OUT --dataloader rosbag [--topic T]`.
"""

import argparse
from pathlib import Path

from mapping.datasets import open_drive
from mapping.pipeline import PipelineConfig, StaticMapPipeline, prepare_output
from mosmap_common import DataError

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("bag", type=Path)
parser.add_argument("out", type=Path)
parser.add_argument("--topic", default=None, help="the PointCloud2 topic (default: the bag's only one)")
parser.add_argument("-n", type=int, default=None, help="process at most N scans")
parser.add_argument("--deskew", action="store_true", help="motion-compensate sweeps with their per-point times")
parser.add_argument("--overwrite", action="store_true", help="replace an earlier run's outputs in OUT")
args = parser.parse_args()

config = PipelineConfig().with_overrides(
    {"data.dataloader": "rosbag", "data.topic": args.topic, "data.n_scans": args.n, "odometry.deskew": args.deskew}
)
try:
    drive = open_drive(args.bag, config.data.dataloader, topic=config.data.topic)
    prepare_output(args.out, config, overwrite=args.overwrite)
except (FileExistsError, DataError) as error:
    parser.exit(2, f"error: {error}\n")
metrics = StaticMapPipeline(drive, args.out, config).run()
print(f"{metrics['scans']} scans of {drive.topic} -> {args.out / 'meshes' / 'belief.ply'}")
