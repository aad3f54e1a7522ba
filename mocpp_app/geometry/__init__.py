"""Geometry: the structure mesh, distances to it, the candidate-waypoint grid, edge headings."""
