"""Coverage: which triangles the robot's cameras see along an edge (ID rendering or ray casting)."""
