"""Where the field is sampled: the occupancy grid, marching along rays, and early termination."""
