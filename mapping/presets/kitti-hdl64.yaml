# Velodyne HDL-64E on a car at 10 Hz (KITTI): MapMOS's settings, the defaults of every section.
odometry:
  voxel_size: 0.5
  min_range: 3.0
  max_range: 100.0
  deskew: false
