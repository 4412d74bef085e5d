"""The map: voxel grids, the signed distance field (numpy and torch), the two frames, loading worlds, pictures."""
