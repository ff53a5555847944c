# Ouster OS1/OS2 on a car at 10 Hz: the driver stamps every point, so scans are deskewed.
odometry:
  voxel_size: 0.5
  min_range: 3.0
  max_range: 100.0
  deskew: true
