# Livox Avia / Mid-40 / Mid-70 (small field of view, non-repetitive pattern, no sweep): KISS-ICP tracks them
# with a finer map and a shorter range; there is nothing to deskew. The local map follows the odometry voxel.
odometry:
  voxel_size: 0.25
  min_range: 1.0
  max_range: 50.0
  deskew: false
