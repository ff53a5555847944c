"""mosmap's pipeline: data I/O, odometry, local map, TSDF, meshes, synthetic drives and the CLI."""
