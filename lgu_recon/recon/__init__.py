"""Maps from a tracked sequence: dense depth, depth filter, point cloud, TSDF mesh, COLMAP model."""
